//! `--help` of every subcommand exits 0 and prints usage.

use tests::*;

fn help(sub: &str) {
    let o = run_microvision_timeout(&[sub, "--help"], std::time::Duration::from_secs(30));
    assert!(
        o.status.success(),
        "microvision {sub} --help: {}",
        describe(&o)
    );
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("Usage"),
        "microvision {sub} --help prints no usage:\n{text}"
    );
    println!("microvision {sub} --help: {} bytes", text.len());
}

#[test]
fn run_help() {
    help("run");
}

#[test]
fn synth_help() {
    help("synth");
}

#[test]
fn demo_help() {
    help("demo");
}
