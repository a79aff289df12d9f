//! Replay cost: for a PNG folder and a multi-page TIFF stack of the same synthetic recording,
//! the time to decode every frame (the producer's source alone) beside the time of the whole
//! pipeline (`microvision run`: three processes, estimation, output files), in one run.
//!
//!     cargo build --release --workspace && cargo bench -p tests --bench replay
//!
//! Options by environment: MV_BENCH_SIZE=WxH (default 640x480), MV_BENCH_CYCLES (default 8).

use producer::source::{Frame, Read};
use std::path::Path;
use std::time::Instant;
use synth::{Format, Scenario, SynthConfig};
use tests::*;

fn decode_all(path: &Path) -> (usize, f64) {
    let mut src = producer::files::open_replay(path).expect("replay opens");
    let mut frame = Frame::default();
    let t0 = Instant::now();
    let mut n = 0;
    loop {
        match src.read_into(&mut frame) {
            Ok(Read::Frame) => n += 1,
            Ok(Read::End) => break,
            Ok(Read::Pending) => continue,
            Err(e) => panic!("decode failed: {e}"),
        }
    }
    (n, t0.elapsed().as_secs_f64())
}

fn main() {
    ensure_built();
    let (w, h) = std::env::var("MV_BENCH_SIZE")
        .ok()
        .and_then(|s| {
            let (a, b) = s.split_once('x')?;
            Some((a.parse().ok()?, b.parse().ok()?))
        })
        .unwrap_or((640u32, 480u32));
    let cycles: u32 = std::env::var("MV_BENCH_CYCLES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(8);
    let tmp = tempdir();
    let rec_dir = tmp.path().join("rec");
    let mut sc = Scenario::sinusoid();
    if let Scenario::Sinusoid { cycles: c, .. } = &mut sc {
        *c = cycles;
    }
    let rec = synth(
        &rec_dir,
        SynthConfig {
            width: w,
            height: h,
            scenario: sc,
            supersample: 2,
            ..SynthConfig::default()
        },
        Format::Both,
    );
    println!("{} frames of {w}x{h}", rec.frame_count());
    for (name, path) in [
        ("PNG folder", rec_dir.join("frames")),
        ("TIFF stack", rec_dir.join("frames.tiff")),
    ] {
        let (n, decode) = decode_all(&path);
        let out = tmp.path().join(format!("out-{}", name.replace(' ', "-")));
        let args = run_args(&path, &rec_dir, 16, &out);
        let t0 = Instant::now();
        let o = run_microvision(&args);
        let pipeline = t0.elapsed().as_secs_f64();
        assert_success(&o, name);
        println!(
            "{name}: decode only {:.1} ms/frame ({n} frames, {:.0} frames/s); whole pipeline {:.1} ms/frame ({:.0} frames/s); ratio {:.1}",
            1e3 * decode / n as f64,
            n as f64 / decode,
            1e3 * pipeline / n as f64,
            n as f64 / pipeline,
            pipeline / decode
        );
    }
}
