//! The `reflectrig-sim` binary: serves the simulated world and renders ground truth.

fn main() -> std::process::ExitCode {
    eprintln!("reflectrig-sim: not built yet; the simulated world comes with issue 3. Nothing was done.");
    std::process::ExitCode::from(2)
}
