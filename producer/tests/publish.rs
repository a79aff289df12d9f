//! The run loop through real iceoryx2 services: headers, bad frames, end of stream,
//! shutdown, a missing subscriber, a dying estimator, and SIGTERM to the real binary.

use iceoryx2::node::Node;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::service::port_factory::PortFactory as _;
use image::{ImageBuffer, Luma};
use producer::{RunError, RunOptions, run_with};
use shared::Config;
use shared::services::{
    ATTACHED, END_TAKEN, Ipc, attached_notifier, create_node, frames_service, open_frames,
    open_heartbeat,
};
use shared::wire::{self, FrameHeader, HeartbeatMsg};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::{Duration, Instant};

fn unique(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "ptest-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

fn px(w: u32, h: u32, seed: u16) -> Vec<u16> {
    (0..w * h).map(|i| i as u16 * 3 + seed).collect()
}

/// f0..f{n-1}.png of 8x4 pixels; `bad` indices are written as garbage.
fn recording(dir: &Path, n: u16, bad: &[u16]) {
    for k in 0..n {
        let p = dir.join(format!("f{k}.png"));
        if bad.contains(&k) {
            std::fs::write(&p, b"\x89PNG broken").unwrap();
        } else {
            ImageBuffer::<Luma<u16>, _>::from_raw(8, 4, px(8, 4, k))
                .unwrap()
                .save(&p)
                .unwrap();
        }
    }
}

type Received = Vec<(FrameHeader, Vec<u16>)>;
type FramesFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u16], FrameHeader>;
type FramesSubscriber = iceoryx2::port::subscriber::Subscriber<Ipc, [u16], FrameHeader>;

/// What a test subscriber does about the word that the estimator gives once it has attached
/// to a new publisher ([`shared::services::attached_notifier`]).
#[derive(Clone, Copy)]
enum Word {
    /// Gives no word (as a subscriber that is not an estimator).
    Never,
    /// Attaches and gives the word as soon as it sees the publisher.
    AtOnce,
    /// Sees the publisher, then neither receives nor attaches for this long (an estimator
    /// busy with its start-up on a loaded machine) before it attaches and gives the word.
    After(Duration),
}

/// Waits (up to 30 s) for the producer's publisher, attaches `sub` to it and gives the word;
/// returns the notifier, for the word that it took the end of stream ([`end_taken`]).
fn attach_and_tell(
    node: &Node<Ipc>,
    pipeline: &str,
    svc: &FramesFactory,
    sub: &FramesSubscriber,
) -> Notifier<Ipc> {
    let word = attached_notifier(node, pipeline).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while svc.dynamic_config().number_of_publishers() == 0 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_micros(200));
    }
    sub.update_connections().unwrap();
    word.notify_with_custom_event_id(ATTACHED).unwrap();
    word
}

/// The estimator's word that it reads no more frames, after which the producer may go.
fn end_taken(word: &Notifier<Ipc>) {
    word.notify_with_custom_event_id(END_TAKEN).unwrap();
}

/// Subscribes as `mv-estimator` in its own thread and collects samples until END_OF_STREAM,
/// giving the attach word as `word` says (and, when it gave that, the word that it took the
/// end).
fn collect(pipeline: &str, backpressure: bool, word: Word) -> std::thread::JoinHandle<Received> {
    let pipeline = pipeline.to_string();
    let (tx, rx) = std::sync::mpsc::channel();
    let h = std::thread::spawn(move || {
        let node = create_node("mv-estimator", &pipeline).unwrap();
        let svc = open_frames(&node, &pipeline, backpressure).unwrap();
        let sub = svc.subscriber_builder().create().unwrap();
        tx.send(()).unwrap();
        let notifier = match word {
            Word::Never => None,
            Word::AtOnce => Some(attach_and_tell(&node, &pipeline, &svc, &sub)),
            Word::After(d) => {
                while svc.dynamic_config().number_of_publishers() == 0 {
                    std::thread::sleep(Duration::from_micros(200));
                }
                std::thread::sleep(d);
                Some(attach_and_tell(&node, &pipeline, &svc, &sub))
            }
        };
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(30);
        while Instant::now() < deadline {
            match sub.receive().unwrap() {
                Some(s) => {
                    let h = *s.user_header();
                    got.push((h, s.payload().to_vec()));
                    if h.is_end() {
                        break;
                    }
                }
                None => std::thread::sleep(Duration::from_micros(200)),
            }
        }
        if let Some(n) = &notifier {
            end_taken(n);
        }
        got
    });
    rx.recv().unwrap();
    h
}

fn opts() -> RunOptions {
    RunOptions {
        subscriber_timeout: Duration::from_secs(10),
        ..Default::default()
    }
}

#[test]
fn replay_publishes_headers_bad_frames_and_end_of_stream() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), 5, &[0, 3]);
    let pipeline = unique("e2e");
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        phases: 3,
        ..Default::default()
    };
    let sub = collect(&pipeline, true, Word::AtOnce);
    let stats = run_with(&cfg, &pipeline, 42, &AtomicBool::new(false), &opts()).unwrap();
    let got = sub.join().unwrap();
    assert_eq!(stats.frames, 5);
    assert_eq!(stats.bad_frames, 2);
    assert!(!stats.interrupted);
    assert_eq!(got.len(), 6, "5 frames and END_OF_STREAM");
    for (k, (h, pixels)) in got[..5].iter().enumerate() {
        assert_eq!(h.format_version, wire::FORMAT_VERSION);
        assert_eq!(h.run_id, 42);
        assert_eq!(h.sequence, k as u64);
        assert_eq!(h.phases, 3);
        assert_eq!(h.phase, (k % 3) as u32);
        assert_eq!(h.cycle, (k / 3) as u64);
        if k == 0 || k == 3 {
            assert!(h.is_bad());
            assert!(pixels.is_empty());
            let text = wire::text(&h.text);
            assert!(text.contains(&format!("f{k}.png")), "{text}");
        } else {
            assert!(!h.is_bad());
            assert_eq!((h.width, h.height, h.stride, h.bit_depth), (8, 4, 8, 16));
            assert_eq!(pixels, &px(8, 4, k as u16));
            assert!(h.timestamp_ns > 0);
        }
    }
    let (end, payload) = &got[5];
    assert!(end.is_end() && payload.is_empty());
    assert_eq!(end.sequence, 5);
}

/// `--phase-offset` shifts the phases of an unpaced replay too (it was ignored there and
/// honoured in a paced one).
#[test]
fn a_replay_honours_the_phase_offset() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), 5, &[]);
    let pipeline = unique("offset");
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        phases: 3,
        phase_offset: 2,
        ..Default::default()
    };
    let sub = collect(&pipeline, true, Word::AtOnce);
    run_with(&cfg, &pipeline, 42, &AtomicBool::new(false), &opts()).unwrap();
    let got = sub.join().unwrap();
    for (k, (h, _)) in got[..5].iter().enumerate() {
        assert_eq!(h.sequence, k as u64);
        // the frame's index in the strobe's sequence: offset 2, 3 phases
        let j = k + 2;
        assert_eq!((h.phase, h.cycle), ((j % 3) as u32, (j / 3) as u64));
    }
}

/// The first frame goes out on the subscriber's word that it attached, not after the
/// longest wait for it (here 20 s, which the run would exceed without the word), and no frame
/// is lost. [`NAMED`] frames, more than the queue holds (see there).
#[test]
fn the_first_frame_goes_out_on_the_word_that_the_subscriber_attached() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), NAMED, &[]);
    let pipeline = unique("word");
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        ..Default::default()
    };
    let sub = collect(&pipeline, true, Word::AtOnce);
    let o = RunOptions {
        attach_timeout: Duration::from_secs(20),
        ..opts()
    };
    let t0 = Instant::now();
    let stats = run_with(&cfg, &pipeline, 5, &AtomicBool::new(false), &o).unwrap();
    let took = t0.elapsed();
    let got = sub.join().unwrap();
    assert_eq!(stats.frames, NAMED as u64);
    let seq: Vec<u64> = got.iter().map(|(h, _)| h.sequence).collect();
    let want: Vec<u64> = (0..=NAMED as u64).collect();
    assert_eq!(seq, want, "every frame, then END_OF_STREAM");
    assert!(got[NAMED as usize].0.is_end());
    assert!(
        took < Duration::from_secs(10),
        "waited {took:?}: the word was not heard"
    );
}

/// The start-up race of a loaded machine: the estimator registered its subscriber but is
/// busy for 1.5 s before it attaches and gives the word. The producer waits for the word (a
/// fixed pause of 0.1 s lost every frame it sent meanwhile: they are sent to no one), so every
/// frame arrives, in order. The recording fits in the queue, so nothing else would hold the
/// producer back.
#[test]
fn a_late_word_still_gets_every_frame() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), 3, &[]);
    let pipeline = unique("late");
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        ..Default::default()
    };
    let sub = collect(&pipeline, true, Word::After(Duration::from_millis(1500)));
    let stats = run_with(&cfg, &pipeline, 6, &AtomicBool::new(false), &opts()).unwrap();
    let got = sub.join().unwrap();
    assert_eq!(stats.frames, 3);
    let seq: Vec<u64> = got.iter().map(|(h, _)| h.sequence).collect();
    assert_eq!(seq, vec![0, 1, 2, 3], "every frame, then END_OF_STREAM");
}

/// A subscriber that never gives the word: the producer sends after `attach_timeout`
/// (shortened here) instead of waiting for ever, and the subscriber, which receives from the
/// start, attaches in its first `receive()` and gets the frames.
#[test]
fn no_word_sends_after_the_attach_timeout() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), NAMED, &[]);
    let pipeline = unique("noword");
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        ..Default::default()
    };
    let sub = collect(&pipeline, true, Word::Never);
    let o = RunOptions {
        attach_timeout: Duration::from_millis(700),
        end_timeout: Duration::from_millis(300),
        ..opts()
    };
    let t0 = Instant::now();
    let stats = run_with(&cfg, &pipeline, 7, &AtomicBool::new(false), &o).unwrap();
    let took = t0.elapsed();
    let got = sub.join().unwrap();
    assert_eq!(stats.frames, NAMED as u64);
    assert!(took >= Duration::from_millis(700), "sent after {took:?}");
    assert!(got.last().is_some_and(|(h, _)| h.is_end()));
}

/// Publishes the recording at `path` and returns what the estimator side received.
fn replay(path: &Path, tag: &str) -> Received {
    let pipeline = unique(tag);
    let cfg = Config {
        replay: Some(path.to_path_buf()),
        ..Default::default()
    };
    let sub = collect(&pipeline, true, Word::AtOnce);
    run_with(&cfg, &pipeline, 3, &AtomicBool::new(false), &opts()).unwrap();
    sub.join().unwrap()
}

/// Frames per recording in [`good_frames_from_files_name_their_file_and_page`]: more samples
/// than the subscriber queue holds (4), so that the producer waits for the subscriber to
/// read: a run that fits in the queue ends at once, and its samples can all be lost when
/// the subscriber had not attached to the publisher before it went away.
const NAMED: u16 = 6;

#[test]
fn good_frames_from_files_name_their_file_and_page() {
    // a folder: each good frame names its file, a bad one keeps its error text
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), NAMED, &[1]);
    let got = replay(dir.path(), "names");
    assert_eq!(
        got.len(),
        usize::from(NAMED) + 1,
        "frames and END_OF_STREAM"
    );
    for (k, (h, _)) in got[..usize::from(NAMED)].iter().enumerate() {
        let text = wire::text(&h.text);
        let file = dir.path().join(format!("f{k}.png"));
        if k == 1 {
            assert!(h.is_bad());
            assert!(
                text.contains("f1.png") && text != file.display().to_string(),
                "{text}"
            );
        } else {
            assert!(!h.is_bad());
            assert_eq!(text, file.display().to_string());
        }
    }
    let (end, _) = got.last().unwrap();
    assert!(end.is_end());
    assert_eq!(wire::text(&end.text), "", "END_OF_STREAM carries no text");

    // a TIFF stack: each frame names the stack and its page
    let stack = dir.path().join("stack.tif");
    let mut enc = tiff::encoder::TiffEncoder::new(std::fs::File::create(&stack).unwrap()).unwrap();
    for k in 0..NAMED {
        enc.write_image::<tiff::encoder::colortype::Gray16>(8, 4, &px(8, 4, k))
            .unwrap();
    }
    drop(enc);
    let got = replay(&stack, "pages");
    assert_eq!(got.len(), usize::from(NAMED) + 1, "pages and END_OF_STREAM");
    for (k, (h, pixels)) in got[..usize::from(NAMED)].iter().enumerate() {
        assert!(!h.is_bad());
        assert_eq!(pixels, &px(8, 4, k as u16));
        assert_eq!(
            wire::text(&h.text),
            format!("{}, page {k}", stack.display())
        );
    }
}

#[test]
fn shutdown_flag_ends_a_looping_replay_with_end_of_stream() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), 3, &[]);
    let pipeline = unique("loop");
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        loop_replay: true,
        fps: 200.0,
        phases: 4,
        ..Default::default()
    };
    let sub = collect(&pipeline, true, Word::AtOnce);
    let shutdown = AtomicBool::new(false);
    let stats = std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(Duration::from_millis(400));
            shutdown.store(true, Ordering::Relaxed);
        });
        run_with(&cfg, &pipeline, 1, &shutdown, &opts()).unwrap()
    });
    let got = sub.join().unwrap();
    assert!(stats.interrupted);
    assert!(stats.passes >= 2, "{stats:?}");
    // paced at 200 frames/s for about 0.4 s
    assert!((20..=120).contains(&stats.frames), "{stats:?}");
    let (end, _) = got.last().unwrap();
    assert!(end.is_end());
    assert_eq!(end.sequence, stats.frames);
    // sequence keeps counting across passes; frames repeat with the recording
    for (k, (h, p)) in got[..got.len() - 1].iter().enumerate() {
        assert_eq!(h.sequence, k as u64);
        assert_eq!(p, &px(8, 4, (k % 3) as u16));
    }
}

#[test]
fn no_subscriber_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), 1, &[]);
    let pipeline = unique("nosub");
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        ..Default::default()
    };
    let o = RunOptions {
        subscriber_timeout: Duration::from_millis(300),
        ..Default::default()
    };
    let e = run_with(&cfg, &pipeline, 1, &AtomicBool::new(false), &o).unwrap_err();
    assert!(matches!(e, RunError::NoSubscriber { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains(&frames_service(&pipeline)) && msg.contains("mv-estimator"),
        "{msg}"
    );
}

#[test]
fn bad_configuration_is_rejected() {
    let pipeline = unique("cfg");
    let e = run_with(
        &Config::default(),
        &pipeline,
        1,
        &AtomicBool::new(false),
        &opts(),
    )
    .unwrap_err();
    assert!(matches!(e, RunError::Config(_)), "{e}");
    let cfg = Config {
        camera: Some("/dev/null".into()),
        ..Default::default()
    };
    let e = run_with(&cfg, &pipeline, 1, &AtomicBool::new(false), &opts()).unwrap_err();
    assert!(e.to_string().contains("/dev/null"), "{e}");
}

type BeatSubscriber =
    iceoryx2::port::subscriber::Subscriber<shared::services::Ipc, HeartbeatMsg, ()>;

/// The heartbeats `sub` receives during `d`.
fn beats_during(sub: &BeatSubscriber, d: Duration) -> Vec<HeartbeatMsg> {
    let mut got = Vec::new();
    let until = Instant::now() + d;
    while Instant::now() < until {
        while let Some(s) = sub.receive().unwrap() {
            got.push(*s);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    got
}

/// Beats of one producer run, about every 100 ms over `d`.
fn assert_beating(beats: &[HeartbeatMsg], run_id: u64, d: Duration) {
    let want = (d.as_millis() / 100 / 2) as usize; // half the nominal rate: a loaded machine
    assert!(beats.len() >= want, "{} beats in {d:?}", beats.len());
    for b in beats {
        assert_eq!((b.role, b.run_id), (wire::role::PRODUCER, run_id), "{b:?}");
    }
    assert!(
        beats.windows(2).all(|w| w[1].beats > w[0].beats),
        "{beats:?}"
    );
}

#[test]
fn a_producer_waiting_for_its_estimator_keeps_beating() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), 1, &[]);
    let pipeline = unique("beat-wait");
    let watcher = create_node("mv-watcher", &pipeline).unwrap();
    let beats = open_heartbeat(&watcher, &pipeline)
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        ..Default::default()
    };
    let o = RunOptions {
        subscriber_timeout: Duration::from_millis(1500),
        ..Default::default()
    };
    let window = Duration::from_millis(1200);
    let got = std::thread::scope(|s| {
        let run = s.spawn(|| run_with(&cfg, &pipeline, 77, &AtomicBool::new(false), &o));
        let got = beats_during(&beats, window);
        let e = run.join().unwrap().unwrap_err();
        assert!(matches!(e, RunError::NoSubscriber { .. }), "{e}");
        got
    });
    assert_beating(&got, 77, window);
}

#[test]
fn a_producer_blocked_on_a_full_queue_keeps_beating() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), 3, &[]);
    let pipeline = unique("beat-blocked");
    let estimator = create_node("mv-estimator", &pipeline).unwrap();
    let frames = open_frames(&estimator, &pipeline, true).unwrap();
    let never_reads = frames.subscriber_builder().create().unwrap();
    let beats = open_heartbeat(&estimator, &pipeline)
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        loop_replay: true,
        ..Default::default()
    };
    let o = RunOptions {
        shutdown_grace: Duration::from_millis(100),
        ..opts()
    };
    let shutdown = AtomicBool::new(false);
    let window = Duration::from_millis(1000);
    let (got, stats) = std::thread::scope(|s| {
        let run = s.spawn(|| run_with(&cfg, &pipeline, 78, &shutdown, &o));
        // the subscriber attaches to the new publisher (without reading: an estimator
        // stuck behind a slow sink); the producer fills its queue and blocks in send
        let attach = Instant::now();
        while attach.elapsed() < Duration::from_millis(500) {
            never_reads.update_connections().unwrap();
            std::thread::sleep(Duration::from_millis(10));
        }
        while beats.receive().unwrap().is_some() {}
        let got = beats_during(&beats, window);
        assert!(
            !run.is_finished(),
            "the producer must block on backpressure"
        );
        shutdown.store(true, Ordering::Relaxed);
        (got, run.join().unwrap().unwrap())
    });
    assert!(stats.interrupted && stats.frames <= 8, "{stats:?}");
    assert_beating(&got, 78, window);
}

const CHILD_ENV: &str = "MV_PRODUCER_TEST_CHILD_PIPELINE";

/// Not a test on its own: the body of the child process of
/// `a_dying_estimator_ends_the_run_quickly`, which runs it with `--ignored --exact` (it
/// does nothing unless the variable is set, so `--include-ignored` does not hang on it).
#[test]
#[ignore = "child process of a_dying_estimator_ends_the_run_quickly"]
fn child_estimator_that_never_reads() {
    let Ok(pipeline) = std::env::var(CHILD_ENV) else {
        return;
    };
    let node = create_node("mv-estimator", &pipeline).unwrap();
    let svc = open_frames(&node, &pipeline, true).unwrap();
    let sub = svc.subscriber_builder().create().unwrap();
    let _word = attach_and_tell(&node, &pipeline, &svc, &sub);
    std::thread::sleep(Duration::from_secs(60));
}

#[test]
fn a_dying_estimator_ends_the_run_quickly() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), 3, &[]);
    let pipeline = unique("dies");
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "child_estimator_that_never_reads",
            "--ignored",
            "--test-threads=1",
        ])
        .env(CHILD_ENV, &pipeline)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let cfg = Config {
        replay: Some(dir.path().to_path_buf()),
        loop_replay: true,
        ..Default::default()
    };
    let killed_at = std::thread::scope(|s| {
        let run = s.spawn(|| run_with(&cfg, &pipeline, 1, &AtomicBool::new(false), &opts()));
        // the producer fills the child's queue and blocks in send
        std::thread::sleep(Duration::from_millis(1500));
        assert!(
            !run.is_finished(),
            "the producer must block on backpressure"
        );
        child.kill().unwrap();
        let killed_at = Instant::now();
        let e = run.join().unwrap().unwrap_err();
        assert!(matches!(e, RunError::PeerGone { .. }), "{e}");
        assert!(e.to_string().contains("mv-estimator"), "{e}");
        killed_at
    });
    let _ = child.wait();
    assert!(
        killed_at.elapsed() < Duration::from_secs(2),
        "took {:?}",
        killed_at.elapsed()
    );
}

#[test]
fn sigterm_ends_the_binary_cleanly_with_end_of_stream() {
    let dir = tempfile::tempdir().unwrap();
    recording(dir.path(), 3, &[1]);
    let pipeline = unique("sigterm");
    let node = create_node("mv-estimator", &pipeline).unwrap();
    let svc = open_frames(&node, &pipeline, true).unwrap();
    let sub = svc.subscriber_builder().create().unwrap();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_mv-producer"))
        .args(["--pipeline", &pipeline, "--run-id", "9", "--phases", "3"])
        .arg("--replay")
        .arg(dir.path())
        .args(["--loop", "--fps", "500"])
        .spawn()
        .unwrap();
    let word = attach_and_tell(&node, &pipeline, &svc, &sub);
    let mut got = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut signalled = false;
    while Instant::now() < deadline {
        match sub.receive().unwrap() {
            Some(s) => {
                got.push(*s.user_header());
                if s.user_header().is_end() {
                    break;
                }
            }
            None => std::thread::sleep(Duration::from_micros(200)),
        }
        if got.len() >= 10 && !signalled {
            let ok = std::process::Command::new("kill")
                .args(["-TERM", &child.id().to_string()])
                .status()
                .unwrap();
            assert!(ok.success());
            signalled = true;
        }
    }
    end_taken(&word);
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    let end = got.last().unwrap();
    assert!(end.is_end(), "END_OF_STREAM after SIGTERM");
    assert_eq!(end.sequence as usize, got.len() - 1);
    for (k, h) in got[..got.len() - 1].iter().enumerate() {
        assert_eq!(h.sequence, k as u64);
        assert_eq!(h.run_id, 9);
        assert_eq!(h.phase, (k % 3) as u32);
        assert_eq!(h.is_bad(), k % 3 == 1);
    }
}
