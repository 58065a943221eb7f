//! Errors of a rig config, and where in the file each one is.
//!
//! Validation names a key path (`camera.exposures_s[2]`); this module turns that path, or a
//! byte span from the TOML parser, into a file, line and column by walking the spanned
//! document tree. So no raw type has to carry spans, and every error says where it is.

use std::fmt;
use std::ops::Range;
use std::path::PathBuf;

use toml::de::{DeTable, DeValue};

/// One step of a key path: a table key or an array index.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum KeySegment {
    Key(String),
    Index(usize),
}

/// A dotted path to a value in the config, such as `brace.light[3].elevation_deg`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct KeyPath(pub Vec<KeySegment>);

impl KeyPath {
    /// Parses `a.b[2].c`. Keys of a rig config never contain dots or brackets.
    pub fn parse(path: &str) -> KeyPath {
        let mut segments = Vec::new();
        for part in path.split('.').filter(|p| !p.is_empty()) {
            let mut rest = part;
            if let Some(open) = rest.find('[') {
                segments.push(KeySegment::Key(rest[..open].to_string()));
                rest = &rest[open..];
                while let Some(close) = rest.find(']') {
                    if let Ok(i) = rest[1..close].parse() {
                        segments.push(KeySegment::Index(i));
                    }
                    rest = &rest[close + 1..];
                }
            } else {
                segments.push(KeySegment::Key(rest.to_string()));
            }
        }
        KeyPath(segments)
    }

    pub fn child(&self, key: &str) -> KeyPath {
        let mut segments = self.0.clone();
        segments.push(KeySegment::Key(key.to_string()));
        KeyPath(segments)
    }
}

impl fmt::Display for KeyPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (n, segment) in self.0.iter().enumerate() {
            match segment {
                KeySegment::Key(k) if n == 0 => write!(f, "{k}")?,
                KeySegment::Key(k) => write!(f, ".{k}")?,
                KeySegment::Index(i) => write!(f, "[{i}]")?,
            }
        }
        Ok(())
    }
}

/// A place in a config file. Line and column are 1-based; column counts characters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Location {
    pub file: PathBuf,
    pub line: usize,
    pub column: usize,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}:{}", self.file.display(), self.line, self.column)
    }
}

/// Everything that can be wrong with a rig config. Every variant but those about the file
/// itself (`Read`, `NotAFile`, `TooLarge`) says where in it.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read at all.
    #[error("{}: cannot read the rig config: {source}", file.display())]
    Read {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The path is a folder, a device or a pipe, not a config file.
    #[error("{}: not a regular file; give the path of a rig config (.toml)", file.display())]
    NotAFile { file: PathBuf },
    /// The file is larger than any rig config.
    #[error("{}: larger than {limit} bytes, which no rig config is; is it the right file?", file.display())]
    TooLarge { file: PathBuf, limit: u64 },
    /// The file is not TOML.
    #[error("{at}: not valid TOML: {message}")]
    Syntax { at: Location, message: String },
    /// A key that a rig config does not have (usually a misspelling).
    #[error("{at}: {key}: unknown key{}", closest.as_ref().map(|c| format!("; did you mean `{c}`?")).unwrap_or_else(|| format!("; expected one of {}", expected.join(", "))))]
    UnknownKey { at: Location, key: KeyPath, closest: Option<String>, expected: Vec<String> },
    /// A key that must be there is not.
    #[error("{at}: {key}: missing; add it ({expected})")]
    MissingKey { at: Location, key: KeyPath, expected: String },
    /// A value of the wrong kind (a string where a number belongs, an unknown protocol name).
    #[error("{at}: {key}: {message}")]
    WrongType { at: Location, key: KeyPath, message: String },
    /// A value that parses but would break the rig or the maths.
    #[error("{at}: {key}: found {found}, expected {expected}")]
    Invalid { at: Location, key: KeyPath, found: String, expected: String },
}

impl ConfigError {
    /// Where the error is, when it is in the file.
    pub fn location(&self) -> Option<&Location> {
        match self {
            ConfigError::Read { .. } | ConfigError::NotAFile { .. } | ConfigError::TooLarge { .. } => None,
            ConfigError::Syntax { at, .. }
            | ConfigError::UnknownKey { at, .. }
            | ConfigError::MissingKey { at, .. }
            | ConfigError::WrongType { at, .. }
            | ConfigError::Invalid { at, .. } => Some(at),
        }
    }
}

/// A validation failure before it knows where it is: what validation code returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Invalid {
    pub key: KeyPath,
    pub found: String,
    pub expected: String,
}

impl Invalid {
    pub fn new(key: &str, found: impl fmt::Display, expected: impl Into<String>) -> Invalid {
        Invalid { key: KeyPath::parse(key), found: found.to_string(), expected: expected.into() }
    }
}

/// Called with a key path, its key's span, its value's span and whether it is a table.
type Visit<'v> = &'v mut dyn FnMut(&KeyPath, Range<usize>, Range<usize>, bool);

/// The source text of a config and its spanned tree, for turning paths and spans into places.
pub struct SourceMap<'a> {
    pub file: PathBuf,
    pub text: &'a str,
    root: Option<toml::Spanned<DeTable<'a>>>,
}

impl<'a> SourceMap<'a> {
    /// Parses the document tree. A syntax error is returned as [`ConfigError::Syntax`].
    pub fn new(file: PathBuf, text: &'a str) -> Result<SourceMap<'a>, ConfigError> {
        match DeTable::parse(text) {
            Ok(root) => Ok(SourceMap { file, text, root: Some(root) }),
            Err(e) => {
                let offset = e.span().map(|s| s.start).unwrap_or(0);
                let map = SourceMap { file, text, root: None };
                Err(ConfigError::Syntax { at: map.location_of_offset(offset), message: e.message().trim().to_string() })
            }
        }
    }

    pub fn location_of_offset(&self, offset: usize) -> Location {
        let offset = offset.min(self.text.len());
        let before = &self.text[..offset];
        let line = before.matches('\n').count() + 1;
        let line_start = before.rfind('\n').map(|i| i + 1).unwrap_or(0);
        let column = before[line_start..].chars().count() + 1;
        Location { file: self.file.clone(), line, column }
    }

    /// The span of the value at `path`, or of its nearest ancestor that is in the file
    /// (a key left out falls back to its table).
    pub fn span_of(&self, path: &KeyPath) -> Range<usize> {
        let mut best: Option<(usize, Range<usize>)> = None;
        self.walk(&mut |p, _, value_span, _| {
            let depth = p.0.len();
            if path.0.starts_with(&p.0) && best.as_ref().is_none_or(|(d, _)| depth > *d) {
                best = Some((depth, value_span));
            }
        });
        best.map(|(_, s)| s).unwrap_or(0..0)
    }

    /// The source text of the value at `path`, when it is a value written in the file
    /// (not a table, whose span is only its header).
    pub fn text_of(&self, path: &KeyPath) -> Option<&'a str> {
        let mut found = None;
        self.walk(&mut |p, _, value_span, is_table| {
            if p == path && !is_table {
                found = Some(value_span);
            }
        });
        found.filter(|s| !s.is_empty()).map(|s| self.text[s].trim())
    }

    /// The key path of the innermost key or value whose span holds `span`. Spans of
    /// tables cover only their headers, so this searches every key for the tightest fit
    /// rather than descending by containment.
    pub fn path_at(&self, span: &Range<usize>) -> KeyPath {
        let holds = |s: &Range<usize>| s.start <= span.start && span.end <= s.end.max(s.start + 1);
        let mut best: Option<(usize, KeyPath)> = None;
        self.walk(&mut |path, key_span, value_span, _| {
            for s in [key_span, value_span] {
                if holds(&s) && best.as_ref().is_none_or(|(len, _)| s.len() < *len) {
                    best = Some((s.len(), path.clone()));
                }
            }
        });
        best.map(|(_, p)| p).unwrap_or_default()
    }

    /// Calls `visit(path, key span, value span, is table)` for every value in the file.
    fn walk(&self, visit: Visit<'_>) {
        fn value(v: &toml::Spanned<DeValue>, key_span: Range<usize>, path: &mut KeyPath, visit: Visit<'_>) {
            visit(path, key_span, v.span(), matches!(v.get_ref(), DeValue::Table(_)));
            match v.get_ref() {
                DeValue::Table(t) => table(t, path, visit),
                DeValue::Array(a) => {
                    for (i, item) in a.iter().enumerate() {
                        path.0.push(KeySegment::Index(i));
                        value(item, item.span(), path, visit);
                        path.0.pop();
                    }
                }
                _ => {}
            }
        }
        fn table(t: &DeTable, path: &mut KeyPath, visit: Visit<'_>) {
            for (k, v) in t.iter() {
                path.0.push(KeySegment::Key(k.get_ref().to_string()));
                value(v, k.span(), path, visit);
                path.0.pop();
            }
        }
        if let Some(root) = &self.root {
            table(root.get_ref(), &mut KeyPath::default(), visit);
        }
    }

    /// Locates a validation failure; `found` becomes what the file says, when it says it.
    pub fn locate(&self, invalid: Invalid) -> ConfigError {
        let span = self.span_of(&invalid.key);
        let found = self.text_of(&invalid.key).map(str::to_string).unwrap_or(invalid.found);
        ConfigError::Invalid { at: self.location_of_offset(span.start), key: invalid.key, found, expected: invalid.expected }
    }

    /// Turns a serde error from `toml` into the matching variant, with its place and key.
    pub fn from_serde(&self, error: &toml::de::Error) -> ConfigError {
        let span = error.span().unwrap_or(0..0);
        let at = self.location_of_offset(span.start);
        let message = error.message().trim().to_string();
        let path = self.path_at(&span);
        if let Some(rest) = message.strip_prefix("unknown field `") {
            let (key, tail) = rest.split_once('`').unwrap_or((rest, ""));
            let expected: Vec<String> = tail.split('`').skip(1).step_by(2).map(str::to_string).collect();
            let mut key_path = path;
            if key_path.0.last() != Some(&KeySegment::Key(key.to_string())) {
                key_path.0.push(KeySegment::Key(key.to_string()));
            }
            return ConfigError::UnknownKey { at, key: key_path, closest: closest_key(key, &expected), expected };
        }
        if let Some(rest) = message.strip_prefix("missing field `") {
            let key = rest.split('`').next().unwrap_or(rest);
            return ConfigError::MissingKey { at, key: path.child(key), expected: "see rig-configs/lightstage.toml for every key with its meaning".into() };
        }
        ConfigError::WrongType { at, key: path, message }
    }
}

/// The valid key nearest to a misspelt one, when it is near enough to be the one meant.
pub fn closest_key(found: &str, valid: &[String]) -> Option<String> {
    valid
        .iter()
        .map(|v| (strsim::damerau_levenshtein(found, v), v))
        .filter(|(d, v)| *d <= (v.len().max(found.len()) / 3).max(2))
        .min_by_key(|(d, _)| *d)
        .map(|(_, v)| v.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_paths_print_as_they_parse() {
        for p in ["camera", "camera.exposures_s[2]", "brace.light[3].elevation_deg"] {
            assert_eq!(KeyPath::parse(p).to_string(), p);
        }
    }

    #[test]
    fn closest_key_finds_a_misspelling_and_nothing_for_nonsense() {
        let valid: Vec<String> = ["exposures_s", "black_level", "backend"].map(String::from).to_vec();
        assert_eq!(closest_key("exposure_s", &valid).as_deref(), Some("exposures_s"));
        assert_eq!(closest_key("blak_level", &valid).as_deref(), Some("black_level"));
        assert_eq!(closest_key("zzzzzzzzzz", &valid), None);
    }

    #[test]
    fn spans_resolve_to_line_and_column() {
        let text = "[rig]\nname = \"x\"\n[camera]\nexposures_s = [0.1, -1.0]\n";
        let map = SourceMap::new("f.toml".into(), text).unwrap();
        let path = KeyPath::parse("camera.exposures_s[1]");
        let span = map.span_of(&path);
        let at = map.location_of_offset(span.start);
        assert_eq!((at.line, at.column), (4, 21));
        assert_eq!(map.text_of(&path), Some("-1.0"));
        assert_eq!(map.path_at(&span), path);
    }
}
