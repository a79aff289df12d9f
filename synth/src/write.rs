//! Writing a recording to disk:
//!
//! ```text
//! DIR/frames/frame_00000.png ...  16-bit gray PNG per frame (10-bit values)   [Png]
//! DIR/frames.tiff                 one multi-page 16-bit gray TIFF            [Tiff]
//! DIR/background.png              16-bit mirror background (one exposure)
//! DIR/background_stack.tiff       16 exposures of it, multi-page (average for flat field)
//! DIR/mask.png                    8-bit, 255 on the plate in frame 0
//! DIR/truth.csv                   frame,phase,cycle,angle_deg,tx_px,ty_px
//! DIR/truth_harmonics.csv         cycle,harmonic,pp_deg,phase_deg
//! DIR/scene.json                  the config plus derived geometry
//! ```

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use ::image::{ImageBuffer, Luma};
use serde::Serialize;
use tiff::encoder::{TiffEncoder, colortype};

use super::{Recording, SynthConfig, SynthError};

/// Mirror exposures in `background_stack.tiff`.
pub const BACKGROUND_EXPOSURES: u32 = 16;

/// Which frame container [`Recording::write`] produces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// `frames/frame_NNNNN.png`.
    Png,
    /// `frames.tiff`.
    Tiff,
    /// Both.
    Both,
}

/// `scene.json`: every parameter plus the derived geometry, in pixels.
#[derive(Serialize)]
struct SceneJson<'a> {
    config: &'a SynthConfig,
    frame_count: usize,
    centre_px: [f64; 2],
    pivot_px: [f64; 2],
    plate_rect_px: [f64; 4],
    psf_sigma_px: f64,
    um_per_px: f64,
    conventions: &'static str,
}

const CONVENTIONS: &str = "pixel (r,c) centred at x=c,y=r; x right, y down; angle>0 counter-clockwise \
on screen; x' = px + cos(a)(x-px) + sin(a)(y-py) + tx, y' = py - sin(a)(x-px) + cos(a)(y-py) + ty; \
truth is relative to frame 0; tx_px,ty_px = translation of centre_px; values are 10-bit (0..=1023) \
in 16-bit containers";

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn save_png16(path: &Path, w: usize, h: usize, data: Vec<u16>) -> Result<(), SynthError> {
    let img: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(w as u32, h as u32, data).expect("buffer matches frame size");
    img.save(path).map_err(|source| SynthError::Image {
        path: path.to_path_buf(),
        source,
    })
}

fn write_csv<T: Serialize>(path: &Path, header: &[&str], rows: &[T]) -> Result<(), SynthError> {
    let csv_err = |source| SynthError::Csv {
        path: path.to_path_buf(),
        source,
    };
    // the header is written by hand so that a table without rows still has it
    let mut w = csv::WriterBuilder::new()
        .has_headers(false)
        .from_path(path)
        .map_err(csv_err)?;
    w.write_record(header).map_err(csv_err)?;
    for row in rows {
        w.serialize(row).map_err(csv_err)?;
    }
    w.flush().map_err(io_err(path))
}

impl Recording {
    /// Writes every frame as `dir/frames/frame_NNNNN.png` (creating the folders), one frame
    /// in memory at a time.
    pub fn write_png_sequence(&self, dir: &Path) -> Result<(), SynthError> {
        let frames = dir.join("frames");
        fs::create_dir_all(&frames).map_err(io_err(&frames))?;
        for i in 0..self.frame_count() {
            let path = frames.join(format!("frame_{i:05}.png"));
            save_png16(&path, self.width(), self.height(), self.render_frame(i))?;
        }
        Ok(())
    }

    /// Writes every frame as one page of a multi-page 16-bit gray TIFF at `path`.
    pub fn write_tiff_stack(&self, path: &Path) -> Result<(), SynthError> {
        self.write_pages(path, self.frame_count(), |i, buf| {
            self.render_frame_into(i, buf)
        })
    }

    /// Writes `n` exposures of the mirror background as one multi-page 16-bit TIFF (what a
    /// user records to average the background's own noise away).
    pub fn write_background_stack(&self, path: &Path, n: u32) -> Result<(), SynthError> {
        self.write_pages(path, n as usize, |k, buf| {
            buf.copy_from_slice(&self.background_exposure(k as u32))
        })
    }

    /// A multi-page 16-bit gray TIFF of `n` frame-sized pages, page `i` filled by `page`.
    fn write_pages(
        &self,
        path: &Path,
        n: usize,
        mut page: impl FnMut(usize, &mut [u16]),
    ) -> Result<(), SynthError> {
        let tiff_err = |source| SynthError::Tiff {
            path: path.to_path_buf(),
            source,
        };
        let file = File::create(path).map_err(io_err(path))?;
        let mut out = BufWriter::new(file);
        {
            let mut enc = TiffEncoder::new(&mut out).map_err(tiff_err)?;
            let mut buf = vec![0u16; self.width() * self.height()];
            let (w, h) = (self.width() as u32, self.height() as u32);
            for i in 0..n {
                page(i, &mut buf);
                enc.write_image::<colortype::Gray16>(w, h, &buf)
                    .map_err(tiff_err)?;
            }
        }
        // Flush here so that a failed write is reported, not lost in `Drop`.
        out.flush().map_err(io_err(path))
    }

    /// Writes the frames (`format`), background, mask, truth tables and `scene.json` into
    /// `dir` (created if missing). See the module docs of `write.rs` for the layout.
    pub fn write(&self, dir: &Path, format: Format) -> Result<(), SynthError> {
        fs::create_dir_all(dir).map_err(io_err(dir))?;
        if matches!(format, Format::Png | Format::Both) {
            self.write_png_sequence(dir)?;
        }
        if matches!(format, Format::Tiff | Format::Both) {
            self.write_tiff_stack(&dir.join("frames.tiff"))?;
        }
        let (w, h) = (self.width(), self.height());
        save_png16(&dir.join("background.png"), w, h, self.background())?;
        self.write_background_stack(&dir.join("background_stack.tiff"), BACKGROUND_EXPOSURES)?;
        let mask_path = dir.join("mask.png");
        let mask: ImageBuffer<Luma<u8>, Vec<u8>> =
            ImageBuffer::from_raw(w as u32, h as u32, self.mask()).expect("mask matches frame");
        mask.save(&mask_path).map_err(|source| SynthError::Image {
            path: mask_path.clone(),
            source,
        })?;
        write_csv(
            &dir.join("truth.csv"),
            &["frame", "phase", "cycle", "angle_deg", "tx_px", "ty_px"],
            &self.truth_rows(),
        )?;
        write_csv(
            &dir.join("truth_harmonics.csv"),
            &["cycle", "harmonic", "pp_deg", "phase_deg"],
            &self.truth_harmonics(),
        )?;

        let json_path: PathBuf = dir.join("scene.json");
        let json = SceneJson {
            config: self.config(),
            frame_count: self.frame_count(),
            centre_px: self.centre(),
            pivot_px: self.pivot(),
            plate_rect_px: self.plate_rect(),
            psf_sigma_px: self.psf_sigma_px(),
            um_per_px: self.config().scene.um_per_px,
            conventions: CONVENTIONS,
        };
        let file = File::create(&json_path).map_err(io_err(&json_path))?;
        serde_json::to_writer_pretty(BufWriter::new(file), &json).map_err(|source| {
            SynthError::Json {
                path: json_path.clone(),
                source,
            }
        })
    }
}
