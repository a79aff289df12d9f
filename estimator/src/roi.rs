//! Regions of interest: square tiles over the moving part (from a mask), an explicit list
//! (CSV or TOML), or a rectangle. A layout knows each ROI's centre, which the rotation fits
//! use.

use crate::image::Image;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Pixels kept clear of the frame border (derivative filter support and spline margin).
pub const BORDER: usize = 3;

/// A rectangle of pixels: columns `x..x+w`, rows `y..y+h`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub struct Roi {
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
}

impl Roi {
    /// Centre in image coordinates (x = column, y = row).
    pub fn centre(&self) -> [f64; 2] {
        [
            self.x as f64 + (self.w as f64 - 1.0) / 2.0,
            self.y as f64 + (self.h as f64 - 1.0) / 2.0,
        ]
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RoiError {
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error(
        "ROI {index} ({x},{y},{w},{h}) is not inside the {width}x{height} frame with a {border}-pixel border"
    )]
    Outside {
        index: usize,
        x: usize,
        y: usize,
        w: usize,
        h: usize,
        width: usize,
        height: usize,
        border: usize,
    },
    #[error(
        "no {size}x{size} ROI fits inside the mask{origin} (need at least 3 ROIs for a rotation)"
    )]
    NoRoom { size: usize, origin: String },
    #[error("ROI size {0} is outside 16..=256")]
    Size(usize),
    /// The same rectangle twice: its pixels would count twice in the fit, and the SEs
    /// would be too small (they assume independent ROIs).
    #[error("ROIs {first} and {second} are the same rectangle ({x},{y},{w},{h}): give each once")]
    Duplicate {
        first: usize,
        second: usize,
        x: usize,
        y: usize,
        w: usize,
        h: usize,
    },
    #[error("mask {path} is {got_w}x{got_h}, frames are {want_w}x{want_h}")]
    MaskSize {
        path: PathBuf,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
}

/// The ROIs of a run and the frame size they were laid out for.
#[derive(Debug, Clone, PartialEq)]
pub struct RoiLayout {
    pub width: usize,
    pub height: usize,
    pub rois: Vec<Roi>,
}

impl RoiLayout {
    /// Validates explicit ROIs against the frame size.
    pub fn new(width: usize, height: usize, rois: Vec<Roi>) -> Result<Self, RoiError> {
        for (index, r) in rois.iter().enumerate() {
            let ok = r.w >= 4
                && r.h >= 4
                && r.x >= BORDER
                && r.y >= BORDER
                && r.x + r.w + BORDER <= width
                && r.y + r.h + BORDER <= height;
            if !ok {
                return Err(RoiError::Outside {
                    index,
                    x: r.x,
                    y: r.y,
                    w: r.w,
                    h: r.h,
                    width,
                    height,
                    border: BORDER,
                });
            }
        }
        let mut seen = std::collections::HashMap::with_capacity(rois.len());
        for (index, r) in rois.iter().enumerate() {
            if let Some(&first) = seen.get(&(r.x, r.y, r.w, r.h)) {
                return Err(RoiError::Duplicate {
                    first,
                    second: index,
                    x: r.x,
                    y: r.y,
                    w: r.w,
                    h: r.h,
                });
            }
            seen.insert((r.x, r.y, r.w, r.h), index);
        }
        Ok(Self {
            width,
            height,
            rois,
        })
    }

    /// Tiles squares of side `size` over the pixels where `inside(x, y)` holds, keeping only
    /// tiles fully inside; the grid is centred on the region's bounding box.
    pub fn tile(
        width: usize,
        height: usize,
        size: usize,
        inside: impl Fn(usize, usize) -> bool,
    ) -> Result<Self, RoiError> {
        let bbox = Self::bounding_box(width, height, &inside);
        Self::tile_shifted(width, height, size, bbox, [0, 0], &inside)
    }

    /// The bounding box `[x0, y0, x1, y1)` of the pixels where `inside(x, y)` holds, at least
    /// `BORDER` px from the frame's edges; None where there are none.
    fn bounding_box(
        width: usize,
        height: usize,
        inside: &impl Fn(usize, usize) -> bool,
    ) -> Option<[usize; 4]> {
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
        for y in BORDER..height.saturating_sub(BORDER) {
            for x in BORDER..width.saturating_sub(BORDER) {
                if inside(x, y) {
                    x0 = x0.min(x);
                    y0 = y0.min(y);
                    x1 = x1.max(x + 1);
                    y1 = y1.max(y + 1);
                }
            }
        }
        (x1 > x0 && y1 > y0).then_some([x0, y0, x1, y1])
    }

    /// [`RoiLayout::tile`] in the region's bounding box `bbox`
    /// ([`RoiLayout::bounding_box`]) with the grid moved by `shift` px (right and down, each
    /// below `size`; the grid still starts inside the bounding box).
    fn tile_shifted(
        width: usize,
        height: usize,
        size: usize,
        bbox: Option<[usize; 4]>,
        shift: [usize; 2],
        inside: &impl Fn(usize, usize) -> bool,
    ) -> Result<Self, RoiError> {
        if !(16..=256).contains(&size) {
            return Err(RoiError::Size(size));
        }
        let mut rois = Vec::new();
        if let Some([x0, y0, x1, y1]) = bbox {
            let (nx, ny) = ((x1 - x0) / size, (y1 - y0) / size);
            let ox = x0 + (((x1 - x0) - nx * size) / 2 + shift[0]) % size.max(1);
            let oy = y0 + (((y1 - y0) - ny * size) / 2 + shift[1]) % size.max(1);
            // a shifted grid holds one square fewer where it no longer fits the box (and
            // none where the box is narrower than a square and the shift takes the grid's
            // start past its end)
            let nx = x1.saturating_sub(ox) / size;
            let ny = y1.saturating_sub(oy) / size;
            for j in 0..ny {
                for i in 0..nx {
                    let r = Roi {
                        x: ox + i * size,
                        y: oy + j * size,
                        w: size,
                        h: size,
                    };
                    let full = (r.y..r.y + size).all(|y| (r.x..r.x + size).all(|x| inside(x, y)));
                    if full {
                        rois.push(r);
                    }
                }
            }
        }
        Self::new(width, height, rois)
    }

    /// [`RoiLayout::from_mask`] with the grid placed where it holds the most ROIs: moved by
    /// every eighth of `size` across and down (ties keep the smaller move, the centred grid
    /// first). For a mask found from the motion, whose outline follows the part's motion
    /// rather than a drawn rectangle: its edges slant by a few px, and the centred grid can
    /// lose a whole row to them (a 320x240 long run: 13 ROIs centred, 20 moved).
    pub fn from_mask_fitted(mask: &Image, size: usize, origin: &Path) -> Result<Self, RoiError> {
        let (w, h) = (mask.width, mask.height);
        let inside = |x: usize, y: usize| mask.at(x, y) > 0.0;
        let bbox = Self::bounding_box(w, h, &inside);
        let step = (size / 8).max(1);
        // the centred grid (shift 0) first: a later grid must hold more to replace it
        let mut best = Self::tile_shifted(w, h, size, bbox, [0, 0], &inside)?;
        for sy in (0..size).step_by(step) {
            for sx in (0..size).step_by(step).filter(|&sx| (sx, sy) != (0, 0)) {
                let l = Self::tile_shifted(w, h, size, bbox, [sx, sy], &inside)?;
                if l.rois.len() > best.rois.len() {
                    best = l;
                }
            }
        }
        if best.rois.len() < 3 {
            return Err(RoiError::NoRoom {
                size,
                origin: format!(" {}", origin.display()),
            });
        }
        Ok(best)
    }

    /// Tiles the nonzero pixels of a mask image (8- or 16-bit PNG).
    pub fn from_mask(mask: &Image, size: usize, origin: &Path) -> Result<Self, RoiError> {
        let layout = Self::tile(mask.width, mask.height, size, |x, y| mask.at(x, y) > 0.0)?;
        if layout.rois.len() < 3 {
            return Err(RoiError::NoRoom {
                size,
                origin: format!(" {}", origin.display()),
            });
        }
        Ok(layout)
    }

    /// Tiles a rectangle (x, y, w, h).
    pub fn rectangle(
        width: usize,
        height: usize,
        rect: Roi,
        size: usize,
    ) -> Result<Self, RoiError> {
        let layout = Self::tile(width, height, size, |x, y| {
            x >= rect.x && x < rect.x + rect.w && y >= rect.y && y < rect.y + rect.h
        })?;
        if layout.rois.len() < 3 {
            return Err(RoiError::NoRoom {
                size,
                origin: format!(" rectangle {:?}", rect),
            });
        }
        Ok(layout)
    }

    /// Reads an explicit ROI list: CSV (see [`rois_from_csv`]), or TOML with `[[roi]]`
    /// tables.
    pub fn from_file(path: &Path, width: usize, height: usize) -> Result<Self, RoiError> {
        let err = |reason: String| RoiError::File {
            path: path.to_path_buf(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let rois: Vec<Roi> = if path.extension().is_some_and(|e| e == "toml") {
            #[derive(Deserialize)]
            #[serde(deny_unknown_fields)]
            struct File {
                roi: Vec<Roi>,
            }
            toml::from_str::<File>(&text)
                .map_err(|e| err(e.message().to_string()))?
                .roi
        } else {
            rois_from_csv(&text).map_err(err)?
        };
        if rois.len() < 3 {
            return Err(err(format!("{} ROIs given, need at least 3", rois.len())));
        }
        Self::new(width, height, rois)
    }

    pub fn centres(&self) -> Vec<[f64; 2]> {
        self.rois.iter().map(Roi::centre).collect()
    }
}

/// The ROIs of a CSV list: columns `x,y,w,h` (pixels; x, y the top-left corner), with a
/// header naming them in any order (case-insensitive; ImageJ's `BX,BY,Width,Height` too)
/// or without one (the first row all numbers: those four columns in that order);
/// commas or semicolons; whole numbers, `12.0` accepted. The error names the row and the
/// column.
pub fn rois_from_csv(text: &str) -> Result<Vec<Roi>, String> {
    let first = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
    let delimiter = if first.contains(';') && !first.contains(',') {
        b';'
    } else {
        b','
    };
    let mut rd = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .has_headers(false)
        .flexible(true)
        .delimiter(delimiter)
        .from_reader(text.as_bytes());
    let mut records = rd.records().peekable();
    let names = ["x", "y", "w", "h"];
    let numeric =
        |r: &csv::StringRecord| r.len() >= 4 && r.iter().take(4).all(|f| f.parse::<f64>().is_ok());
    let (columns, mut row) = match records.peek() {
        Some(Ok(r)) if numeric(r) => ([0, 1, 2, 3], 0),
        Some(Ok(r)) => {
            let header: Vec<String> = r.iter().map(|f| f.to_ascii_lowercase()).collect();
            let aliases: [&[&str]; 4] = [
                &["x", "bx"],
                &["y", "by"],
                &["w", "width"],
                &["h", "height"],
            ];
            let mut cols = [0usize; 4];
            for (k, alias) in aliases.iter().enumerate() {
                cols[k] = header
                    .iter()
                    .position(|h| alias.contains(&h.as_str()))
                    .ok_or_else(|| {
                        format!(
                            "the header ({}) has no {} column: give x,y,w,h (a header is optional)",
                            r.iter().collect::<Vec<_>>().join(","),
                            names[k]
                        )
                    })?;
            }
            records.next();
            (cols, 1)
        }
        Some(Err(e)) => return Err(format!("row 1: {e}")),
        None => ([0, 1, 2, 3], 0),
    };
    let mut rois = Vec::new();
    for r in records {
        row += 1;
        let r = r.map_err(|e| format!("row {row}: {e}"))?;
        if r.iter().all(|f| f.is_empty()) {
            continue;
        }
        let mut v = [0usize; 4];
        for (k, &c) in columns.iter().enumerate() {
            let f = r.get(c).unwrap_or("");
            v[k] = f
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x >= 0.0 && x.fract() == 0.0 && *x < 1e9)
                .map(|x| x as usize)
                .ok_or_else(|| {
                    format!(
                        "row {row}: {} = {f:?} is not a whole number of pixels >= 0",
                        names[k]
                    )
                })?;
        }
        rois.push(Roi {
            x: v[0],
            y: v[1],
            w: v[2],
            h: v[3],
        });
    }
    Ok(rois)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Header or none, any column order, ImageJ's names, semicolons, `12.0`; errors name
    /// the row and the column.
    #[test]
    fn roi_csv_forms() {
        let want = vec![
            Roi {
                x: 10,
                y: 12,
                w: 20,
                h: 22,
            },
            Roi {
                x: 40,
                y: 10,
                w: 20,
                h: 20,
            },
        ];
        for text in [
            "x,y,w,h\n10,12,20,22\n40,10,20,20\n",
            "10,12,20,22\n40,10,20,20\n",
            "h,w,y,x\n22,20,12,10\n20,20,10,40\n",
            " BX , BY , Width , Height \n10.0,12,20,22\n\n40,10,20,20\n",
            "x;y;w;h\n10;12;20;22\n40;10;20;20\n",
            "10;12;20;22\r\n40;10;20;20\r\n",
        ] {
            assert_eq!(rois_from_csv(text).unwrap(), want, "{text:?}");
        }
        let e = rois_from_csv("x,y,w,h\n10,12,20,22\n40,-10,20,20\n").unwrap_err();
        assert!(e.contains("row 3") && e.contains("y = \"-10\""), "{e}");
        let e = rois_from_csv("x,y,w,h\n10,12,20.5,22\n").unwrap_err();
        assert!(e.contains("row 2") && e.contains("w ="), "{e}");
        let e = rois_from_csv("left,top,width,height\n10,12,20,22\n").unwrap_err();
        assert!(e.contains("no x column"), "{e}");
        let e = rois_from_csv("1,2,3\n").unwrap_err();
        assert!(e.contains("no x column") || e.contains("row"), "{e}");
    }

    #[test]
    fn tiles_only_fully_inside_squares() {
        // a disc of radius 60 in a 200x160 frame
        let (w, h) = (200, 160);
        let inside = |x: usize, y: usize| {
            let dx = x as f64 - 100.0;
            let dy = y as f64 - 80.0;
            dx * dx + dy * dy <= 60.0 * 60.0
        };
        let l = RoiLayout::tile(w, h, 32, inside).unwrap();
        assert!(!l.rois.is_empty());
        for r in &l.rois {
            for (x, y) in [
                (r.x, r.y),
                (r.x + 31, r.y),
                (r.x, r.y + 31),
                (r.x + 31, r.y + 31),
            ] {
                assert!(inside(x, y));
            }
        }
        // 2x2 squares of 32 fit around the centre at least
        assert!(l.rois.len() >= 4, "{}", l.rois.len());
    }

    /// A mask whose top edge slants by 7 px over its width: the centred grid loses its top
    /// row to the slant, the fitted one keeps it; both tile only inside.
    #[test]
    fn the_fitted_grid_keeps_the_row_a_slanted_edge_costs_the_centred_one() {
        let (w, h) = (300, 120);
        let inside = |x: usize, y: usize| {
            (6..294).contains(&x) && y >= 10 + x / 43 && y < 10 + 6 + 3 * 32 + 1
        };
        let mask = Image {
            width: w,
            height: h,
            data: (0..w * h)
                .map(|k| if inside(k % w, k / w) { 1.0 } else { 0.0 })
                .collect(),
        };
        let centred = RoiLayout::from_mask(&mask, 32, Path::new("m")).unwrap();
        let fitted = RoiLayout::from_mask_fitted(&mask, 32, Path::new("m")).unwrap();
        for r in &fitted.rois {
            assert!((r.y..r.y + 32).all(|y| (r.x..r.x + 32).all(|x| inside(x, y))));
        }
        assert_eq!(fitted.rois.len(), 3 * 9, "three full rows of nine");
        assert!(
            centred.rois.len() < fitted.rois.len(),
            "{}",
            centred.rois.len()
        );
    }

    /// A mask narrower than a ROI across (and tall): no shifted grid fits, and the answer is
    /// the error that says so, not a grid started past the box's end (which wrapped around
    /// in a release build and read outside the mask).
    #[test]
    fn a_mask_narrower_than_a_roi_is_no_room_for_any_shift() {
        let (w, h) = (200, 160);
        let mask = Image {
            width: w,
            height: h,
            data: (0..w * h)
                .map(|k| {
                    let (x, y) = (k % w, k / w);
                    if (90..110).contains(&x) && (10..150).contains(&y) {
                        1.0
                    } else {
                        0.0
                    }
                })
                .collect(),
        };
        let e = RoiLayout::from_mask_fitted(&mask, 32, Path::new("m")).unwrap_err();
        assert!(matches!(e, RoiError::NoRoom { size: 32, .. }), "{e}");
    }

    #[test]
    fn centre_convention() {
        let r = Roi {
            x: 10,
            y: 20,
            w: 64,
            h: 64,
        };
        assert_eq!(r.centre(), [41.5, 51.5]);
    }

    #[test]
    fn outside_roi_is_rejected_with_its_index() {
        let e = RoiLayout::new(
            100,
            100,
            vec![Roi {
                x: 90,
                y: 10,
                w: 20,
                h: 20,
            }],
        )
        .unwrap_err();
        assert!(e.to_string().contains("ROI 0"), "{e}");
    }

    #[test]
    fn small_mask_has_no_room() {
        let mut m = Image::zeros(100, 100);
        for y in 10..30 {
            for x in 10..30 {
                m.data[y * 100 + x] = 1.0;
            }
        }
        let e = RoiLayout::from_mask(&m, 64, Path::new("mask.png")).unwrap_err();
        assert!(e.to_string().contains("mask.png"), "{e}");
    }

    #[test]
    fn reads_csv_and_toml_lists() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("rois.csv");
        std::fs::write(&csv, "x,y,w,h\n10,10,20,20\n40,10,20,20\n10,40,20,20\n").unwrap();
        let l = RoiLayout::from_file(&csv, 100, 100).unwrap();
        assert_eq!(l.rois.len(), 3);
        let t = dir.path().join("rois.toml");
        std::fs::write(
            &t,
            "[[roi]]\nx=10\ny=10\nw=20\nh=20\n[[roi]]\nx=40\ny=10\nw=20\nh=20\n[[roi]]\nx=10\ny=40\nw=20\nh=20\n",
        )
        .unwrap();
        assert_eq!(RoiLayout::from_file(&t, 100, 100).unwrap(), l);
        std::fs::write(&csv, "x,y,w,h\n10,ten,20,20\n").unwrap();
        let e = RoiLayout::from_file(&csv, 100, 100).unwrap_err();
        assert!(e.to_string().contains("rois.csv"), "{e}");
        // the same rectangle twice (its pixels would count twice, the SEs too small)
        std::fs::write(
            &csv,
            "x,y,w,h\n10,10,20,20\n40,10,20,20\n10,40,20,20\n40,10,20,20\n",
        )
        .unwrap();
        let e = RoiLayout::from_file(&csv, 100, 100)
            .unwrap_err()
            .to_string();
        assert!(e.contains("ROIs 1 and 3 are the same rectangle"), "{e}");
    }
}
