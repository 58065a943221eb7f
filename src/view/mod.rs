//! `reflectrig view`: a page on 127.0.0.1 that relights a field in the browser
//! ([`field`]), or shows a running capture from the daemon's events ([`daemon`]).
//!
//! Every request's path starts with a random token that `view` prints in its URL; any
//! other path gets 403, so another local user or a web page elsewhere cannot read the
//! field or steer the daemon. The server reads nothing but what it was started with: the
//! field, the environment maps found at start, the daemon's socket and the dataset the
//! daemon names. The pages and their scripts are compiled into the binary. Like
//! [`crate::daemon::serve`], [`serve`] takes its listener and a shutdown future, so tests
//! start it on a port of their own.

pub mod daemon;
pub mod field;
pub mod gpu;

use std::future::{Future, IntoFuture};
use std::io::Read;

use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Router;
use tokio::net::TcpListener;

/// A token of 128 random bits, as 32 hex digits.
pub fn random_token() -> std::io::Result<String> {
    let mut bytes = [0u8; 16];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// The whole site: `pages` under `/TOKEN/`, 403 everywhere else.
pub fn site(token: &str, pages: Router) -> Router {
    Router::new()
        .nest_service(&format!("/{token}"), pages)
        .fallback(|| async { refusal(StatusCode::FORBIDDEN, "this address needs the token: open the URL that `reflectrig view` printed") })
}

/// Serves `site` on `listener` until `shutdown` resolves, then stops at once: a page's
/// event stream stays open for as long as the page does, so waiting for the open
/// connections to end could wait forever, and nothing served is left half-done by
/// stopping (the daemon's session is the daemon's).
pub async fn serve(listener: TcpListener, site: Router, shutdown: impl Future<Output = ()> + Send + 'static) -> std::io::Result<()> {
    tokio::select! {
        served = axum::serve(listener, site).into_future() => served,
        () = shutdown => Ok(()),
    }
}

/// A plain-text error answer.
pub fn refusal(status: StatusCode, why: impl Into<String>) -> Response {
    (status, [(header::CONTENT_TYPE, "text/plain; charset=utf-8"), (header::CACHE_CONTROL, "no-store")], why.into()).into_response()
}

/// An 8-bit RGB image as a PNG answer.
pub fn png(width: usize, height: usize, rgb: Vec<u8>) -> Result<Response, String> {
    let image = image::RgbImage::from_raw(width as u32, height as u32, rgb).ok_or_else(|| format!("not a {width} × {height} image"))?;
    let mut bytes = Vec::new();
    image.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png).map_err(|e| e.to_string())?;
    Ok(([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "no-store")], bytes).into_response())
}

/// A file compiled into the binary.
pub fn embedded(content_type: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "no-store")], body).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_32_hex_digits_and_differ() {
        let (a, b) = (random_token().unwrap(), random_token().unwrap());
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, b);
    }
}
