//! The README's first command, `microvision demo`: every cycle is measured and its p-p
//! error printed; the worst stays within a guard near the measured figure.

use tests::*;

#[test]
fn the_demo_measures_every_cycle() {
    ensure_built();
    let tmp = tempdir();
    let out = tmp.path().join("demo");
    let o = run_microvision(&["demo", "--out", out.to_str().unwrap(), "--force"]);
    assert!(o.status.success(), "microvision demo: {}", describe(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    let cycles = text.lines().filter(|l| l.starts_with("cycle ")).count();
    assert_eq!(cycles, 4, "{text}");
    let worst: f64 = text
        .lines()
        .find_map(|l| l.strip_prefix("demo: worst p-p error "))
        .and_then(|l| l.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no worst p-p line:\n{text}"));
    println!("demo: worst p-p error {worst} mdeg over {cycles} cycles");
    // measured 0.37 mdeg; guard at about 1.5x
    assert!(worst <= 0.6, "worst p-p error {worst} mdeg");
}
