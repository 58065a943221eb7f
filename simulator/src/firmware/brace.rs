//! The light brace's controller, both ways it can be spoken to.
//!
//! Line protocol (ASCII, `\n`-terminated, one reply per line): `ID?` → `BRACE <n> <fw>`,
//! `L <i> <level>` → `OK L <i> <level>`, `OFF` → `OK OFF`, errors `ERR <code> <text>`.
//! ENTTEC DMX USB Pro: label-6 frames `7E 06 len_lsb len_msb 00 <channels> E7`, channel
//! i + 1 drives light i; no reply; malformed frames are dropped, as a widget does.
//! Both write the levels the brace is driving into the slice they are given.

pub const FIRMWARE: &str = "reflectrig-sim-1.0";

/// Error codes of the line protocol.
pub const ERR_UNKNOWN: u8 = 1;
pub const ERR_INDEX: u8 = 2;
pub const ERR_LEVEL: u8 = 3;
pub const ERR_DRIVER: u8 = 5;

#[derive(Debug, Clone)]
pub struct LineBrace {
    line: Vec<u8>,
    out: Vec<u8>,
    commands: u64,
    error_at_command: Vec<u64>,
}

impl LineBrace {
    pub fn new(error_at_command: &[u64]) -> LineBrace {
        LineBrace { line: Vec::new(), out: Vec::new(), commands: 0, error_at_command: error_at_command.to_vec() }
    }

    pub fn take_output(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.out)
    }

    /// A power cycle: half-received lines and unsent replies are gone. Fault counts stay,
    /// so an injected fault fires once per world, not once per boot.
    pub fn reboot(&mut self) {
        self.line.clear();
        self.out.clear();
    }

    pub fn feed(&mut self, byte: u8, levels: &mut [u8]) {
        match byte {
            b'\n' => {
                let line = std::mem::take(&mut self.line);
                let text = String::from_utf8_lossy(&line).trim().to_string();
                if !text.is_empty() {
                    let reply = self.execute(&text, levels);
                    self.out.extend_from_slice(reply.as_bytes());
                    self.out.push(b'\n');
                }
            }
            _ if self.line.len() < 128 => self.line.push(byte),
            _ => {}
        }
    }

    fn execute(&mut self, text: &str, levels: &mut [u8]) -> String {
        self.commands += 1;
        if self.error_at_command.contains(&self.commands) {
            return format!("ERR {ERR_DRIVER} LED driver fault");
        }
        let words: Vec<&str> = text.split_whitespace().collect();
        match words.as_slice() {
            ["ID?"] => format!("BRACE {} {FIRMWARE}", levels.len()),
            ["OFF"] => {
                levels.iter_mut().for_each(|l| *l = 0);
                "OK OFF".into()
            }
            ["L", i, level] => {
                let Some(i) = i.parse::<usize>().ok().filter(|&i| i < levels.len()) else {
                    return format!("ERR {ERR_INDEX} light index out of range 0-{}", levels.len() - 1);
                };
                let Ok(level) = level.parse::<u8>() else {
                    return format!("ERR {ERR_LEVEL} level out of range 0-255");
                };
                levels[i] = level;
                format!("OK L {i} {level}")
            }
            _ => format!("ERR {ERR_UNKNOWN} unknown command"),
        }
    }
}

/// The DMX widget's receive state: frames are parsed as bytes arrive.
#[derive(Debug, Clone, Default)]
pub struct DmxBrace {
    frame: Vec<u8>,
}

const SOM: u8 = 0x7E;
const EOM: u8 = 0xE7;
const LABEL_OUTPUT: u8 = 6;
/// DMX512: a start code and up to 512 channels.
const MAX_DATA: usize = 513;

impl DmxBrace {
    pub fn feed(&mut self, byte: u8, levels: &mut [u8]) {
        if self.frame.is_empty() {
            if byte == SOM {
                self.frame.push(byte);
            }
            return;
        }
        self.frame.push(byte);
        if self.frame.len() < 4 {
            return;
        }
        let len = usize::from(self.frame[2]) | usize::from(self.frame[3]) << 8;
        if len > MAX_DATA {
            // Not a frame: resynchronise on the next start byte.
            return self.resync();
        }
        if self.frame.len() < 4 + len + 1 {
            return;
        }
        let frame = std::mem::take(&mut self.frame);
        if frame[4 + len] != EOM {
            // Drop it, but a start byte inside may begin the real frame.
            if let Some(p) = frame[1..].iter().position(|&b| b == SOM) {
                for &b in &frame[1 + p..] {
                    self.feed(b, levels);
                }
            }
            return;
        }
        let data = &frame[4..4 + len];
        if frame[1] == LABEL_OUTPUT && !data.is_empty() && data[0] == 0 {
            for (i, level) in levels.iter_mut().enumerate() {
                *level = data.get(i + 1).copied().unwrap_or(0);
            }
        }
    }

    fn resync(&mut self) {
        let frame = std::mem::take(&mut self.frame);
        if let Some(p) = frame[1..].iter().position(|&b| b == SOM) {
            self.frame = frame[1 + p..].to_vec();
        }
    }
}

/// An ENTTEC label-6 frame setting `levels` (what a controller sends).
pub fn dmx_frame(levels: &[u8]) -> Vec<u8> {
    let len = levels.len() + 1;
    let mut f = vec![SOM, LABEL_OUTPUT, (len & 0xFF) as u8, (len >> 8) as u8, 0];
    f.extend_from_slice(levels);
    f.push(EOM);
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    fn send(b: &mut LineBrace, s: &str, levels: &mut [u8]) -> String {
        for &c in s.as_bytes() {
            b.feed(c, levels);
        }
        String::from_utf8(b.take_output()).unwrap()
    }

    #[test]
    fn the_line_protocol_answers_every_line_byte_for_byte() {
        let mut b = LineBrace::new(&[]);
        let mut levels = [0u8; 40];
        assert_eq!(send(&mut b, "ID?\n", &mut levels), "BRACE 40 reflectrig-sim-1.0\n");
        assert_eq!(send(&mut b, "L 7 255\n", &mut levels), "OK L 7 255\n");
        assert_eq!(levels[7], 255);
        assert_eq!(send(&mut b, "L 40 1\n", &mut levels), "ERR 2 light index out of range 0-39\n");
        assert_eq!(send(&mut b, "L 3 256\n", &mut levels), "ERR 3 level out of range 0-255\n");
        assert_eq!(send(&mut b, "BLINK\n", &mut levels), "ERR 1 unknown command\n");
        assert_eq!(send(&mut b, "OFF\n", &mut levels), "OK OFF\n");
        assert_eq!(levels, [0; 40]);
    }

    #[test]
    fn an_injected_driver_fault_answers_err_and_changes_nothing() {
        let mut b = LineBrace::new(&[2]);
        let mut levels = [0u8; 4];
        assert_eq!(send(&mut b, "L 1 9\n", &mut levels), "OK L 1 9\n");
        assert_eq!(send(&mut b, "L 2 9\n", &mut levels), "ERR 5 LED driver fault\n");
        assert_eq!(levels, [0, 9, 0, 0]);
    }

    #[test]
    fn dmx_frames_set_levels_and_malformed_ones_are_ignored() {
        let mut d = DmxBrace::default();
        let mut levels = [0u8; 4];
        for b in dmx_frame(&[1, 2, 3, 4]) {
            d.feed(b, &mut levels);
        }
        assert_eq!(levels, [1, 2, 3, 4]);
        // Bad end byte, then a good frame right behind it.
        let mut bad = dmx_frame(&[9, 9, 9, 9]);
        *bad.last_mut().unwrap() = 0x00;
        let good = dmx_frame(&[5, 0, 0, 6]);
        for b in bad.into_iter().chain(good) {
            d.feed(b, &mut levels);
        }
        assert_eq!(levels, [5, 0, 0, 6]);
        // Wrong label, non-zero start code, noise: nothing changes.
        let mut other = dmx_frame(&[7, 7, 7, 7]);
        other[1] = 3;
        let mut start = dmx_frame(&[7, 7, 7, 7]);
        start[4] = 0xCC;
        for b in other.into_iter().chain(start).chain([0x12, 0x34]) {
            d.feed(b, &mut levels);
        }
        assert_eq!(levels, [5, 0, 0, 6]);
        // A short frame turns off the lights it does not mention.
        for b in dmx_frame(&[8]) {
            d.feed(b, &mut levels);
        }
        assert_eq!(levels, [8, 0, 0, 0]);
    }
}
