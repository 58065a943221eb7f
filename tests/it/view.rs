//! `reflectrig view` in a real headless Chromium (Debian's `chromium` and
//! `chromium-driver`, which `./test.sh` installs), driven over WebDriver: the shader's
//! frame against `reflectrig relight` for the same light and display mapping (with
//! specular lobes too), a drag on the hemisphere that changes the image, the server's
//! frames where WebGL is off, the token's refusal, and the daemon's page steering a
//! capture.

use crate::common;

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{reflectrig, said, sim_small_path};
use fantoccini::actions::{InputSource, MouseActions, PointerAction, MOUSE_BUTTON_LEFT};
use fantoccini::{Client, ClientBuilder, Locator};
use reflectrig_core::image_io::{display_bytes, preview_white, read_exr_rgb};

/// A child process killed when dropped.
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// chromedriver on a port of its own, and a headless Chromium session through it.
async fn browser(extra: &[&str]) -> (Running, Client) {
    for tool in ["/usr/bin/chromium", "/usr/bin/chromedriver"] {
        assert!(
            Path::new(tool).is_file(),
            "{tool} is missing: `./test.sh` installs Debian's chromium and chromium-driver (apt-get install -y chromium chromium-driver)"
        );
    }
    let port = free_port();
    let driver = Running(Command::new("/usr/bin/chromedriver").arg(format!("--port={port}")).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap());
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(t0.elapsed() < Duration::from_secs(30), "chromedriver did not listen");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut args = vec!["--headless", "--no-sandbox", "--window-size=1200,900", "--force-device-scale-factor=1"];
    args.extend_from_slice(extra);
    let mut caps = serde_json::Map::new();
    caps.insert("goog:chromeOptions".into(), serde_json::json!({ "binary": "/usr/bin/chromium", "args": args }));
    let connector = hyper_util::client::legacy::connect::HttpConnector::new();
    let client = ClientBuilder::new(connector).capabilities(caps).connect(&format!("http://127.0.0.1:{port}")).await.unwrap();
    (driver, client)
}

/// Waits until `script` (a JavaScript expression) is true in the page.
async fn until(client: &Client, script: &str, what: &str) {
    let t0 = Instant::now();
    loop {
        let v = client.execute(&format!("return !!({script});"), vec![]).await.unwrap();
        if v == serde_json::Value::Bool(true) {
            return;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            let body = client.execute("return document.body.outerHTML.slice(0, 2000);", vec![]).await.unwrap();
            panic!("timed out waiting for {what}: {body}");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn data(client: &Client, key: &str) -> String {
    client.execute(&format!("return document.body.dataset.{key} || '';"), vec![]).await.unwrap().as_str().unwrap_or_default().to_string()
}

/// An element's pixels as 8-bit RGB, from WebDriver's screenshot of it.
async fn pixels(client: &Client, css: &str) -> (u32, u32, Vec<u8>) {
    let png = client.find(Locator::Css(css)).await.unwrap().screenshot().await.unwrap();
    let image = image::load_from_memory(&png).unwrap().to_rgb8();
    (image.width(), image.height(), image.into_raw())
}

/// One plain HTTP/1.0 request, the path sent as given (no normalisation); the status.
fn status_of(port: u16, path: &str) -> u16 {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(s, "GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").unwrap();
    let mut answer = String::new();
    let _ = s.read_to_string(&mut answer);
    answer.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0)
}

/// The differences of two 8-bit images: the largest, and the share of values off by more
/// than one level.
fn differences(a: &[u8], b: &[u8]) -> (u8, f64) {
    assert_eq!(a.len(), b.len());
    let d: Vec<u8> = a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).collect();
    (d.iter().copied().max().unwrap_or(0), d.iter().filter(|&&v| v > 1).count() as f64 / d.len() as f64)
}

/// sim-small's field at the default rule, and `relight`'s frame for `light`.
fn field_and_frame(dir: &Path, light: &str) -> (PathBuf, usize, usize, Vec<[f32; 3]>) {
    let data = common::sim_small_dataset();
    let field = dir.join("small.field");
    let out = reflectrig(&["process", data.to_str().unwrap(), "--threshold", "0.002", "--out", field.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    let relit = dir.join("relit");
    let out = reflectrig(&["relight", field.to_str().unwrap(), "--light", light, "--out", relit.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    let (w, h, image) = read_exr_rgb(&relit.join("frame_0000.exr"), 1 << 24).unwrap();
    (field, w, h, image)
}

/// `reflectrig view FIELD`, and the URL it printed.
fn view(field: &Path) -> (Running, String, u16) {
    let mut child =
        Command::new(common::reflectrig_bin()).args(["view", field.to_str().unwrap()]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let url = line.split_whitespace().find(|w| w.starts_with("http://127.0.0.1:")).unwrap_or_else(|| panic!("no URL in `{line}`")).to_string();
    let port = url["http://127.0.0.1:".len()..].split('/').next().unwrap().parse().unwrap();
    (Running(child), url, port)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_browsers_frame_matches_relight_and_a_drag_relights_it() {
    let dir = tempfile::tempdir().unwrap();
    let (field, w, h, image) = field_and_frame(dir.path(), "dir:30:45");
    let (_view, url, port) = view(&field);

    // The token: without it, or with another, nothing is served; no path leaves the site.
    let token = url.trim_end_matches('/').rsplit('/').next().unwrap().to_string();
    assert_eq!(status_of(port, &format!("/{token}/field.json")), 200);
    for path in ["/", "/field.json", "/00000000000000000000000000000000/field.json", &format!("/{}/field.json", &token[..31]), "/../../etc/passwd"] {
        assert_eq!(status_of(port, path), 403, "{path}");
    }
    for path in [format!("/{token}/../../../etc/passwd"), format!("/{token}/%2e%2e/%2e%2e/etc/passwd"), format!("/{token}/nothing")] {
        assert!([403, 404].contains(&status_of(port, &path)), "{path}");
    }

    // The shader's frame under relight's light, shown with relight's white.
    let white = preview_white(&image);
    let (browser_driver, client) = browser(&[]).await;
    client.goto(&format!("{url}#light=dir:30:45&exposure={}&zoom=1", 1.0 / white)).await.unwrap();
    until(&client, "document.body.dataset.frames >= 1", "the first frame").await;
    assert_eq!(data(&client, "mode").await, "webgl", "headless Chromium has WebGL2 (SwiftShader)");
    eprintln!("{}", client.find(Locator::Id("status")).await.unwrap().text().await.unwrap());
    let (sw, sh, shot) = pixels(&client, "#frame").await;
    assert_eq!((sw as usize, sh as usize), (w, h));
    let want = display_bytes(&image, white, true);
    // f16 values against each pixel's scale on the GPU, f32 sums in another order: at
    // most 2 levels anywhere and 1 level for all but 0.5 % of the values (measured here:
    // none differ).
    let (largest, share) = differences(&shot, &want);
    eprintln!("the shader's frame against relight's: largest difference {largest} levels, {:.3} % of values over one level", 100.0 * share);
    assert!(largest <= 2 && share <= 0.005, "largest difference {largest}, {:.2} % over one level", 100.0 * share);

    // A drag across the hemisphere: a new light, another image.
    let hemisphere = client.find(Locator::Css("#hemisphere")).await.unwrap();
    let drag = MouseActions::new("mouse".into())
        .then(PointerAction::MoveToElement { element: hemisphere.clone(), duration: None, x: 60.0, y: 0.0 })
        .then(PointerAction::Down { button: MOUSE_BUTTON_LEFT })
        .then(PointerAction::MoveToElement { element: hemisphere, duration: Some(Duration::from_millis(300)), x: -50.0, y: -40.0 })
        .then(PointerAction::Up { button: MOUSE_BUTTON_LEFT });
    client.perform_actions(drag).await.unwrap();
    until(&client, "document.body.dataset.light && !document.body.dataset.light.startsWith('dir:30.000:45.000')", "a frame under the dragged light").await;
    // The drag's last frame: the count holds still for half a second.
    let mut frames = data(&client, "frames").await;
    loop {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let now = data(&client, "frames").await;
        if now == frames {
            break;
        }
        frames = now;
    }
    let light = data(&client, "light").await;
    let parts: Vec<f64> = light.trim_start_matches("dir:").split(':').map(|v| v.parse().unwrap()).collect();
    // The pointer ended up and to the left of the centre: φ in the second quadrant.
    assert!(parts[1] > 90.0 && parts[1] < 180.0 && parts[0] > 10.0, "{light}");
    let (_, _, dragged) = pixels(&client, "#frame").await;
    let moved = dragged.iter().zip(&shot).filter(|(a, b)| a.abs_diff(**b) > 8).count();
    assert!(moved * 10 > shot.len(), "only {moved} of {} values changed by more than 8 levels", shot.len());
    client.close().await.unwrap();
    drop(browser_driver);

    // Without WebGL the page says so and shows the server's frame: relight's own pixels.
    let (_driver, client) = browser(&["--disable-webgl"]).await;
    client.goto(&format!("{url}#light=dir:30:45&exposure={}&zoom=1", 1.0 / white)).await.unwrap();
    until(&client, "document.body.dataset.frames >= 1", "the server's frame").await;
    assert_eq!(data(&client, "mode").await, "server");
    let message = client.find(Locator::Id("message")).await.unwrap().text().await.unwrap();
    assert!(message.contains("WebGL2 is not available"), "{message}");
    let (sw, sh, served) = pixels(&client, "#served").await;
    assert_eq!((sw as usize, sh as usize), (w, h));
    let (largest, _) = differences(&served, &want);
    assert!(largest <= 1, "the server's frame is {largest} levels off relight's");
    client.close().await.unwrap();
}

/// A field with specular lobes was shown only by the server's frames: the shader did not
/// add them. Now it does, with the values the server integrates per lighting.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_browser_relights_a_field_with_lobes_on_the_gpu_as_relight_does() {
    use reflectrig::field::{file::Reader, mapped::MappedField};
    use reflectrig_core::lighting::Lighting;
    use reflectrig_core::sphere::{theta_phi, LatLong};
    let dir = tempfile::tempdir().unwrap();
    let field = dir.path().join("lobed.field");
    let out = reflectrig(&["process", common::sim_small_dataset().to_str().unwrap(), "--threshold", "0.002", "--lobes", "--out", field.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    // Lit at the centre of its brightest lobe, so that the lobe shows.
    let mapped = MappedField::open(Reader::open(&field).unwrap()).unwrap();
    let brightest = |l: &reflectrig::recon::lobe::Lobe| l.rgb.iter().copied().fold(0.0, f64::max);
    let (p, lobe) = mapped
        .lobes
        .iter()
        .filter(|(_, l)| theta_phi(l.centre).0 < 89f64.to_radians())
        .max_by(|a, b| brightest(&a.1).total_cmp(&brightest(&b.1)))
        .expect("sim-small has lobes");
    let (theta, phi) = theta_phi(lobe.centre);
    let light = format!("dir:{:.3}:{:.3}", theta.to_degrees(), phi.to_degrees());
    let relit = dir.path().join("relit");
    let out = reflectrig(&["relight", field.to_str().unwrap(), "--light", &light, "--out", relit.to_str().unwrap()]);
    assert!(out.status.success(), "{}", said(&out));
    let (w, h, image) = read_exr_rgb(&relit.join("frame_0000.exr"), 1 << 24).unwrap();
    // The brightest value white, so that no pixel clips, the lobe's neither.
    let white = image.iter().flatten().copied().fold(0f32, f32::max);
    let want = display_bytes(&image, white, true);
    let lighting = Lighting::Directional { theta_deg: theta.to_degrees(), phi_deg: phi.to_degrees() };
    let grid = LatLong { cols: mapped.header.grid_cols, rows: mapped.header.grid_rows };
    let added = reflectrig::relight::lobe_values(&[(*p, *lobe)], &lighting, &grid)[0];
    let without: [f32; 3] = std::array::from_fn(|c| image[*p][c] - added[c]);
    let lobe_levels = display_bytes(&[image[*p]], white, true).iter().zip(display_bytes(&[without], white, true)).map(|(a, b)| a.abs_diff(b)).max().unwrap();
    assert!(lobe_levels >= 16, "the lobe adds only {lobe_levels} levels to pixel {p}: this test would not see it left out");

    let (_view, url, _) = view(&field);
    let (_driver, client) = browser(&[]).await;
    client.goto(&format!("{url}#light={light}&exposure={}&zoom=1", 1.0 / white)).await.unwrap();
    until(&client, "document.body.dataset.frames >= 1", "the first frame").await;
    assert_eq!(data(&client, "mode").await, "webgl", "a field with lobes relit on the GPU");
    let (sw, sh, shot) = pixels(&client, "#frame").await;
    assert_eq!((sw as usize, sh as usize), (w, h));
    let (largest, share) = differences(&shot, &want);
    eprintln!("the shader's frame of a field with {} lobes against relight's: largest difference {largest} levels, {:.3} % of values over one level; the brightest lobe adds {lobe_levels} levels", mapped.lobes.len(), 100.0 * share);
    assert!(largest <= 2 && share <= 0.005, "largest difference {largest}, {:.2} % over one level", 100.0 * share);
    client.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_daemon_page_shows_the_capture_and_its_buttons_steer_it() {
    use reflectrig::{daemon, view};
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("d.sock");
    let listener = daemon::bind(&socket).unwrap();
    let (stop_daemon, stopped_daemon) = tokio::sync::oneshot::channel::<()>();
    let daemon_task = tokio::spawn(daemon::serve(listener, async move {
        let _ = stopped_daemon.await;
    }));
    let token = view::random_token().unwrap();
    let tcp = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}/{token}/", tcp.local_addr().unwrap());
    let (stop_view, stopped_view) = tokio::sync::oneshot::channel::<()>();
    let site = view::site(&token, view::daemon::DaemonPages::new(socket.clone()).router());
    let view_task = tokio::spawn(view::serve(tcp, site, async move {
        let _ = stopped_view.await;
    }));

    let (_driver, client) = browser(&[]).await;
    client.goto(&url).await.unwrap();
    until(&client, "document.getElementById('state').textContent.includes('no session')", "the page saying there is no session").await;
    let data_dir = dir.path().join("dataset");
    let (code, body) =
        daemon::client::request(&socket, "POST", "/sessions", Some(serde_json::json!({"config": sim_small_path(), "out": data_dir, "dry_run": true})))
            .await
            .unwrap();
    assert_eq!(code, 201, "{body}");
    until(&client, "Number(document.body.dataset.done) > 0 && (document.body.dataset.preview || '0x0') != '0x0'", "samples done and a preview").await;
    client.find(Locator::Id("pause")).await.unwrap().click().await.unwrap();
    until(&client, "document.body.dataset.state == 'paused'", "the pause").await;
    // Paused, the page's count and its map are the journal's, once the samples still
    // being written when it paused have landed.
    let manifest = reflectrig::dataset::Manifest::read(&data_dir).unwrap();
    let t0 = Instant::now();
    loop {
        let journaled = reflectrig::dataset::journal::Journal::entries(&data_dir, &manifest).unwrap().len().to_string();
        let (done, mapped) = (data(&client, "done").await, data(&client, "mapped").await);
        if done == journaled && mapped == journaled {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "journaled {journaled}, the page says {done} done and maps {mapped}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(data(&client, "preview").await, "48x36", "the last sample's preview at the camera's size");
    client.find(Locator::Id("resume")).await.unwrap().click().await.unwrap();
    until(&client, "document.body.dataset.state == 'capturing'", "the resume").await;
    client.find(Locator::Id("abort")).await.unwrap().click().await.unwrap();
    until(&client, "document.body.dataset.state == 'aborted'", "the abort").await;
    let (_, status) = daemon::client::request(&socket, "GET", "/sessions/current", None).await.unwrap();
    assert_eq!(status["state"], "aborted");
    // Resumed to its end, the capture's [processing] hand-off shows on the page too.
    let (code, body) = daemon::client::request(&socket, "POST", "/sessions", Some(serde_json::json!({"resume": data_dir, "dry_run": true}))).await.unwrap();
    assert_eq!(code, 201, "{body}");
    until(&client, "document.body.dataset.processing == 'processed'", "the processing's end").await;
    let shown = client.find(Locator::Id("processing")).await.unwrap().text().await.unwrap();
    let field = reflectrig::jobs::process::processed_field(&data_dir);
    assert!(shown.contains(&field.display().to_string()) && field.is_file(), "{shown}");
    client.close().await.unwrap();
    let _ = stop_view.send(());
    view_task.await.unwrap().unwrap();
    let _ = stop_daemon.send(());
    daemon_task.await.unwrap().unwrap();
}

#[test]
fn view_refuses_a_missing_field_or_maps_folder_before_serving() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nothing.field");
    let out = reflectrig(&["view", missing.to_str().unwrap()]);
    assert!(!out.status.success() && said(&out).contains("nothing.field") && !said(&out).contains("http://"), "{}", said(&out));
    let out = reflectrig(&["view"]);
    assert!(!out.status.success() && said(&out).contains("--daemon"), "{}", said(&out));
    let out = reflectrig(&["view", missing.to_str().unwrap(), "--daemon"]);
    assert!(!out.status.success() && said(&out).contains("cannot be used with"), "{}", said(&out));
}

/// `view --daemon` with a mistyped socket served a page that only said, in the browser,
/// that nothing answers.
#[test]
fn view_of_a_daemon_that_does_not_answer_says_so_and_still_serves() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("no-daemon.sock");
    let mut child = Command::new(common::reflectrig_bin())
        .args(["view", "--daemon", socket.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let mut running = Running(child);
    assert!(line.contains("http://127.0.0.1:"), "it serves: {line}");
    let _ = running.0.kill();
    let _ = running.0.wait();
    let mut said = String::new();
    stderr.read_to_string(&mut said).unwrap();
    assert!(said.contains(&format!("cannot reach the daemon at {}", socket.display())) && said.contains("once it is"), "{said}");
}
