//! `--loop` replay from memory: the first pass reads (decodes) the recording as usual and
//! keeps a copy of every frame; the later passes hand out those copies instead of decoding
//! the files again, as a camera hands out frames without decoding anything. A 1534x1024
//! 16-bit PNG takes several milliseconds of one core to decode; at 60 frames/s on a small
//! machine that is CPU the estimator then does not get.
//!
//! The copies are kept only while they fit in the budget and only for a pass in which every
//! frame decoded: a recording with a bad frame, or one too large to keep, is read from its
//! files on every pass, as before, so each pass reports its bad frames again. What a pass
//! from memory cannot see is a file changed on disk after the first pass.

use crate::source::{Frame, FrameError, FrameSource, Read, now_ns};
use std::fmt;

/// The default budget for the kept frames, bytes (1 GiB: 340 frames of 1534x1024).
pub const DEFAULT_BUDGET_BYTES: usize = 1 << 30;

/// Where the replay stands.
enum State {
    /// Reading the files; `keeping` while every frame so far decoded and fits the budget.
    Reading { keeping: bool, bytes: usize },
    /// The whole recording is in `frames`: this pass hands out copies, `next` the next one.
    Memory { next: usize },
}

/// A [`FrameSource`] that replays the passes after the first from memory (see the module).
pub struct Looped {
    inner: Box<dyn FrameSource>,
    budget: usize,
    frames: Vec<Frame>,
    state: State,
}

impl fmt::Debug for Looped {
    // not the frames' pixels
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Looped")
            .field("inner", &self.inner)
            .field("budget", &self.budget)
            .field("frames", &self.frames.len())
            .field("from_memory", &self.from_memory())
            .finish()
    }
}

impl Looped {
    /// Wraps `inner`, keeping at most `budget` bytes of pixels.
    pub fn new(inner: Box<dyn FrameSource>, budget: usize) -> Self {
        Self {
            inner,
            budget,
            frames: Vec::new(),
            state: State::Reading {
                keeping: true,
                bytes: 0,
            },
        }
    }

    /// Whether the passes now come from memory.
    pub fn from_memory(&self) -> bool {
        matches!(self.state, State::Memory { .. })
    }

    /// Stops keeping copies (a bad frame, or over the budget) and frees those kept.
    fn give_up(&mut self) {
        self.frames = Vec::new();
        self.state = State::Reading {
            keeping: false,
            bytes: 0,
        };
    }
}

impl FrameSource for Looped {
    fn read_into(&mut self, frame: &mut Frame) -> Result<Read, FrameError> {
        let (keeping, bytes) = match &mut self.state {
            State::Memory { next } => {
                let Some(kept) = self.frames.get(*next) else {
                    return Ok(Read::End);
                };
                *next += 1;
                frame.clone_from(kept);
                // the time it was read, as for a frame read from its file
                frame.timestamp_ns = now_ns();
                return Ok(Read::Frame);
            }
            State::Reading { keeping, bytes } => (*keeping, bytes),
        };
        let read = self.inner.read_into(frame);
        if !keeping {
            return read;
        }
        match read {
            Ok(Read::Frame) => {
                *bytes += frame.pixels.len() * std::mem::size_of::<u16>();
                if *bytes > self.budget {
                    self.give_up();
                } else {
                    self.frames.push(frame.clone());
                }
            }
            Ok(Read::Pending) => {}
            // the pass is complete: the next rewind switches to memory
            Ok(Read::End) => self.frames.shrink_to_fit(),
            Err(_) => self.give_up(),
        }
        read
    }

    fn rewind(&mut self) -> Result<(), FrameError> {
        match self.state {
            State::Reading { keeping: true, .. } if !self.frames.is_empty() => {
                self.state = State::Memory { next: 0 };
                Ok(())
            }
            State::Memory { .. } => {
                self.state = State::Memory { next: 0 };
                Ok(())
            }
            State::Reading { .. } => self.inner.rewind(),
        }
    }

    fn is_live(&self) -> bool {
        self.inner.is_live()
    }

    fn size_hint(&self) -> Option<(u32, u32)> {
        self.inner.size_hint()
    }

    fn describe(&self) -> String {
        self.inner.describe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Frames 0..n of 2x2 pixels (frame `bad` fails to decode), counting the reads.
    #[derive(Debug)]
    struct Counting {
        n: u16,
        next: u16,
        bad: Option<u16>,
        reads: Arc<AtomicUsize>,
    }

    impl FrameSource for Counting {
        fn read_into(&mut self, frame: &mut Frame) -> Result<Read, FrameError> {
            if self.next == self.n {
                return Ok(Read::End);
            }
            let i = self.next;
            self.next += 1;
            self.reads.fetch_add(1, Ordering::Relaxed);
            if self.bad == Some(i) {
                return Err(FrameError::Decode {
                    index: i as u64,
                    at: crate::source::Location {
                        file: format!("frame{i}.png").into(),
                        page: None,
                    },
                    reason: "truncated".into(),
                });
            }
            *frame = Frame {
                width: 2,
                height: 2,
                bit_depth: 16,
                pixels: vec![i; 4],
                name: format!("frame{i}.png"),
                ..Frame::default()
            };
            Ok(Read::Frame)
        }

        fn rewind(&mut self) -> Result<(), FrameError> {
            self.next = 0;
            Ok(())
        }

        fn describe(&self) -> String {
            "counting".into()
        }
    }

    /// `passes` passes through `src`: per pass, each item's first pixel (None: an error).
    fn passes(src: &mut Looped, passes: usize) -> Vec<Vec<Option<u16>>> {
        let mut frame = Frame::default();
        let mut out = Vec::new();
        for p in 0..passes {
            if p > 0 {
                src.rewind().unwrap();
            }
            let mut pass = Vec::new();
            loop {
                match src.read_into(&mut frame) {
                    Ok(Read::Frame) => pass.push(Some(frame.pixels[0])),
                    Ok(Read::End) => break,
                    Ok(Read::Pending) => {}
                    Err(_) => pass.push(None),
                }
            }
            out.push(pass);
        }
        out
    }

    fn counting(n: u16, bad: Option<u16>, budget: usize) -> (Looped, Arc<AtomicUsize>) {
        let reads = Arc::new(AtomicUsize::new(0));
        let inner = Counting {
            n,
            next: 0,
            bad,
            reads: reads.clone(),
        };
        (Looped::new(Box::new(inner), budget), reads)
    }

    #[test]
    fn later_passes_come_from_memory_with_the_same_frames() {
        let (mut src, reads) = counting(3, None, 1 << 20);
        let got = passes(&mut src, 3);
        let pass = vec![Some(0), Some(1), Some(2)];
        assert_eq!(got, vec![pass.clone(), pass.clone(), pass]);
        assert_eq!(reads.load(Ordering::Relaxed), 3, "the files were read once");
        assert!(src.from_memory());
    }

    #[test]
    fn a_recording_over_the_budget_is_read_from_its_files_every_pass() {
        // 8 bytes a frame: two fit, three do not
        let (mut src, reads) = counting(3, None, 16);
        let got = passes(&mut src, 2);
        assert_eq!(got[0], got[1]);
        assert_eq!(reads.load(Ordering::Relaxed), 6);
        assert!(!src.from_memory());
    }

    #[test]
    fn a_bad_frame_is_read_and_reported_again_on_every_pass() {
        let (mut src, reads) = counting(3, Some(1), 1 << 20);
        let got = passes(&mut src, 2);
        let pass = vec![Some(0), None, Some(2)];
        assert_eq!(got, vec![pass.clone(), pass]);
        assert_eq!(reads.load(Ordering::Relaxed), 6);
        assert!(!src.from_memory());
    }
}
