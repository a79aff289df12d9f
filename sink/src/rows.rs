//! The rows of the CSV files, one struct per file. A struct's fields are the file's columns,
//! in order: the header is made from them ([`header`]) and each row is written with
//! `csv::Writer::serialize`, so names and values cannot drift apart.
//!
//! Number cells have a fixed number of decimals per unit ([`DEG`], [`PX`], ...); a NaN,
//! infinite or absent value is an empty cell.

use crate::alarms::Alarm;
use serde::{Serialize, Serializer};
use shared::wire::{EstimateMsg, HarmonicsMsg, MAX_HARMONICS, RoiState, Status};

/// Decimals per unit: angles to 1e-7 degree, pixels to 1e-5 px, harmonic phases to
/// 1e-4 degree, compute times to 0.1 us, z values to 0.01, a ROI's fixed-pattern noise
/// `sigma_f` to 1e-6 (it can be well below 1).
pub(crate) const DEG: usize = 7;
pub(crate) const PX: usize = 5;
pub(crate) const PHASE: usize = 4;
pub(crate) const US: usize = 1;
/// Decimals of milliseconds (latency): microseconds.
pub(crate) const MS: usize = 3;
pub(crate) const Z: usize = 2;
pub(crate) const SIGMA: usize = 6;

/// A number cell with `D` decimals: empty for NaN/inf or `None`.
fn fixed<const D: usize, T, S>(x: &T, s: S) -> Result<S::Ok, S::Error>
where
    T: Copy + Into<Option<f64>>,
    S: Serializer,
{
    match (*x).into() {
        Some(v) if v.is_finite() => s.serialize_str(&format!("{v:.prec$}", prec = D)),
        _ => s.serialize_none(),
    }
}

/// The header of a CSV whose rows are `T`: the column names `csv` gives `T`'s fields when
/// it serializes one.
pub(crate) fn header<T: Serialize + Default>() -> csv::Result<csv::StringRecord> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.serialize(T::default())?;
    let bytes = w
        .into_inner()
        .map_err(|e| csv::Error::from(e.into_error()))?;
    Ok(csv::Reader::from_reader(bytes.as_slice())
        .headers()?
        .clone())
}

/// One row of `rotation.csv` (columns listed in [`crate::writer::ROTATION_HEADER`]).
#[derive(Debug, Default, PartialEq, Serialize)]
#[cfg_attr(test, derive(serde::Deserialize))]
pub(crate) struct RotationRow<'a> {
    pub frame: u64,
    pub phase: Option<u64>,
    pub cycle: Option<u64>,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub angle_deg: Option<f64>,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub angle_se_deg: Option<f64>,
    #[serde(serialize_with = "fixed::<PX, _, _>")]
    pub tx_px: Option<f64>,
    #[serde(serialize_with = "fixed::<PX, _, _>")]
    pub ty_px: Option<f64>,
    #[serde(serialize_with = "fixed::<PX, _, _>")]
    pub rms_px: Option<f64>,
    pub status: &'a str,
    pub rois_used: Option<u32>,
    pub rois_rejected: Option<u32>,
    pub iterations: Option<u32>,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub angle_lsq_deg: Option<f64>,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub angle_wlsq_deg: Option<f64>,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub angle_pairs_deg: Option<f64>,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub angle_pairs_se_deg: Option<f64>,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub angle_pairs_w_deg: Option<f64>,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub angle_pairs_w_se_deg: Option<f64>,
    #[serde(serialize_with = "fixed::<US, _, _>")]
    pub compute_us: Option<f64>,
    pub reason: &'a str,
    /// From the frame's capture time to the moment its row is written, ms (empty when the
    /// capture time is unknown, and for a dropped frame). Last, so that the columns before
    /// it keep their positions.
    #[serde(serialize_with = "fixed::<MS, _, _>")]
    pub latency_ms: Option<f64>,
}

impl<'a> RotationRow<'a> {
    /// The row of a frame estimate with status `status` and reason `reason`. The
    /// measurement cells are empty unless the status is ok; `compute_us` is empty for a
    /// dropped frame; the diagnostic counters are always kept.
    pub fn estimate(
        m: &EstimateMsg,
        status: Status,
        reason: &'a str,
        latency_ms: Option<f64>,
    ) -> Self {
        let ok = status == Status::Ok;
        let meas = |x: f64| ok.then_some(x);
        Self {
            frame: m.sequence,
            phase: Some(m.phase.into()),
            cycle: Some(m.cycle),
            angle_deg: meas(m.angle_deg),
            angle_se_deg: meas(m.angle_se_deg),
            tx_px: meas(m.tx_px),
            ty_px: meas(m.ty_px),
            rms_px: meas(m.rms_px),
            status: status.as_str(),
            rois_used: Some(m.rois_used),
            rois_rejected: Some(m.rois_rejected),
            iterations: Some(m.iterations),
            angle_lsq_deg: meas(m.angle_lsq_deg),
            angle_wlsq_deg: meas(m.angle_wlsq_deg),
            angle_pairs_deg: meas(m.angle_pairs_deg),
            angle_pairs_se_deg: meas(m.angle_pairs_se_deg),
            angle_pairs_w_deg: meas(m.angle_pairs_w_deg),
            angle_pairs_w_se_deg: meas(m.angle_pairs_w_se_deg),
            compute_us: (status != Status::Dropped).then_some(m.compute_us),
            reason,
            latency_ms,
        }
    }

    /// The `dropped` row of a frame the sink found missing: only `frame`, `phase` and
    /// `cycle` (when known), `status` and `reason`.
    pub fn dropped(frame: u64, phase_cycle: Option<(u64, u64)>, reason: &'a str) -> Self {
        Self {
            frame,
            phase: phase_cycle.map(|(p, _)| p),
            cycle: phase_cycle.map(|(_, c)| c),
            status: Status::Dropped.as_str(),
            reason,
            ..Default::default()
        }
    }
}

/// Number of harmonics of `m` that hold values.
pub(crate) fn harmonic_count(m: &HarmonicsMsg) -> usize {
    (m.count as usize).min(MAX_HARMONICS)
}

/// One row of `harmonics.csv`: one harmonic of a cycle's result (columns listed in
/// [`crate::writer::HARMONICS_HEADER`]).
#[derive(Debug, Default, PartialEq, Serialize)]
pub(crate) struct HarmonicRow {
    pub cycle: u64,
    pub harmonic: u32,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub pp_deg: f64,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub pp_se_deg: f64,
    #[serde(serialize_with = "fixed::<PHASE, _, _>")]
    pub phase_deg: f64,
    #[serde(serialize_with = "fixed::<PHASE, _, _>")]
    pub phase_se_deg: f64,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub mean_deg: f64,
}

impl HarmonicRow {
    /// The rows of `m`, one per harmonic (harmonic 1 first).
    pub fn rows(m: &HarmonicsMsg) -> impl Iterator<Item = Self> + '_ {
        (0..harmonic_count(m)).map(move |k| Self {
            cycle: m.cycle,
            harmonic: k as u32 + 1,
            pp_deg: m.pp_deg[k],
            pp_se_deg: m.pp_se_deg[k],
            phase_deg: m.phase_deg[k],
            phase_se_deg: m.phase_se_deg[k],
            mean_deg: m.mean_deg,
        })
    }
}

/// One row of `harmonics_window.csv`: the columns of [`HarmonicRow`] plus `window_cycles`
/// (columns listed in [`crate::writer::WINDOW_HEADER`]). A flat copy, not a flattened
/// [`HarmonicRow`]: `csv` cannot serialize `#[serde(flatten)]`.
#[derive(Debug, Default, PartialEq, Serialize)]
pub(crate) struct WindowRow {
    pub cycle: u64,
    pub harmonic: u32,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub pp_deg: f64,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub pp_se_deg: f64,
    #[serde(serialize_with = "fixed::<PHASE, _, _>")]
    pub phase_deg: f64,
    #[serde(serialize_with = "fixed::<PHASE, _, _>")]
    pub phase_se_deg: f64,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub mean_deg: f64,
    pub window_cycles: u32,
}

impl WindowRow {
    /// The rows of a window result `m`, one per harmonic (harmonic 1 first).
    pub fn rows(m: &HarmonicsMsg) -> impl Iterator<Item = Self> + '_ {
        HarmonicRow::rows(m).map(|h| Self {
            cycle: h.cycle,
            harmonic: h.harmonic,
            pp_deg: h.pp_deg,
            pp_se_deg: h.pp_se_deg,
            phase_deg: h.phase_deg,
            phase_se_deg: h.phase_se_deg,
            mean_deg: h.mean_deg,
            window_cycles: m.window_cycles,
        })
    }
}

/// One row of `events.csv`: one change alarm (columns listed in
/// [`crate::writer::EVENTS_HEADER`]). `size` and `baseline` are degrees for both quantities.
#[derive(Debug, Default, PartialEq, Serialize)]
pub(crate) struct EventRow {
    pub cycle: u64,
    pub quantity: &'static str,
    pub harmonic: u32,
    pub direction: &'static str,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub size: f64,
    #[serde(serialize_with = "fixed::<Z, _, _>")]
    pub z: f64,
    #[serde(serialize_with = "fixed::<DEG, _, _>")]
    pub baseline: f64,
}

impl From<&Alarm> for EventRow {
    fn from(a: &Alarm) -> Self {
        Self {
            cycle: a.cycle,
            quantity: a.quantity.as_str(),
            harmonic: a.harmonic,
            direction: a.direction.as_str(),
            size: a.size,
            z: a.z,
            baseline: a.baseline,
        }
    }
}

/// One row of `rois.csv`: one ROI of the latest ROI state (columns listed in
/// [`crate::writer::ROIS_HEADER`]). `roi` is the ROI's index in the layout.
#[derive(Debug, Default, PartialEq, Serialize)]
pub(crate) struct RoiRow {
    pub roi: usize,
    pub x: u32,
    pub y: u32,
    pub w: u32,
    pub h: u32,
    #[serde(serialize_with = "fixed::<SIGMA, _, _>")]
    pub sigma_f: f64,
    #[serde(serialize_with = "fixed::<PX, _, _>")]
    pub residual_px: f64,
    #[serde(serialize_with = "fixed::<PX, _, _>")]
    pub dx_px: f64,
    #[serde(serialize_with = "fixed::<PX, _, _>")]
    pub dy_px: f64,
    pub used: bool,
}

impl RoiRow {
    /// The row of ROI number `roi`.
    pub fn new(roi: usize, r: &RoiState) -> Self {
        Self {
            roi,
            x: r.x,
            y: r.y,
            w: r.w,
            h: r.h,
            sigma_f: r.sigma_f.into(),
            residual_px: r.residual_px.into(),
            dx_px: r.dx_px.into(),
            dy_px: r.dy_px.into(),
            used: r.used != 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::writer::{HARMONICS_HEADER, ROTATION_HEADER, WINDOW_HEADER};

    fn joined(r: csv::StringRecord) -> String {
        r.iter().collect::<Vec<_>>().join(",")
    }

    /// Serializes `rows` as `csv` does into the files (no header), as text.
    fn text<T: Serialize>(rows: &[T]) -> String {
        let mut w = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(Vec::new());
        for r in rows {
            w.serialize(r).unwrap();
        }
        String::from_utf8(w.into_inner().unwrap()).unwrap()
    }

    #[test]
    fn rotation_header_is_unchanged() {
        let h = joined(header::<RotationRow<'static>>().unwrap());
        assert_eq!(
            h,
            "frame,phase,cycle,angle_deg,angle_se_deg,tx_px,ty_px,rms_px,status,rois_used,\
             rois_rejected,iterations,angle_lsq_deg,angle_wlsq_deg,angle_pairs_deg,\
             angle_pairs_se_deg,angle_pairs_w_deg,angle_pairs_w_se_deg,compute_us,reason,latency_ms"
        );
        assert_eq!(h, ROTATION_HEADER.join(","));
    }

    #[test]
    fn harmonics_headers_are_unchanged() {
        let h = joined(header::<HarmonicRow>().unwrap());
        assert_eq!(
            h,
            "cycle,harmonic,pp_deg,pp_se_deg,phase_deg,phase_se_deg,mean_deg"
        );
        assert_eq!(h, HARMONICS_HEADER.join(","));
        let w = joined(header::<WindowRow>().unwrap());
        assert_eq!(
            w,
            "cycle,harmonic,pp_deg,pp_se_deg,phase_deg,phase_se_deg,mean_deg,window_cycles"
        );
        assert_eq!(w, WINDOW_HEADER.join(","));
    }

    #[test]
    fn events_and_rois_headers_are_unchanged() {
        let e = joined(header::<EventRow>().unwrap());
        assert_eq!(e, "cycle,quantity,harmonic,direction,size,z,baseline");
        assert_eq!(e, crate::writer::EVENTS_HEADER.join(","));
        let r = joined(header::<RoiRow>().unwrap());
        assert_eq!(r, "roi,x,y,w,h,sigma_f,residual_px,dx_px,dy_px,used");
        assert_eq!(r, crate::writer::ROIS_HEADER.join(","));
    }

    #[test]
    fn event_and_roi_rows_have_their_units() {
        use crate::alarms::{Direction, Quantity};
        let a = Alarm {
            cycle: 181,
            quantity: Quantity::Pp,
            harmonic: 1,
            direction: Direction::Down,
            size: -0.0300125,
            z: -38.4567,
            baseline: 0.4291,
        };
        assert_eq!(
            text(&[EventRow::from(&a)]),
            "181,pp,1,down,-0.0300125,-38.46,0.4291000\n"
        );
        let r = RoiState {
            x: 32,
            y: 64,
            w: 32,
            h: 32,
            sigma_f: 1.5,
            residual_px: f32::NAN,
            dx_px: 0.25,
            dy_px: -0.5,
            used: 0,
            _reserved: 0,
        };
        assert_eq!(
            text(&[RoiRow::new(3, &r)]),
            "3,32,64,32,32,1.500000,,0.25000,-0.50000,false\n"
        );
    }

    #[test]
    fn rotation_row_round_trips() {
        // Values exact at their number of decimals, so text and back gives them again.
        let row = RotationRow {
            frame: 12,
            phase: Some(3),
            cycle: Some(2),
            angle_deg: Some(-0.125),
            angle_se_deg: Some(0.0001),
            tx_px: Some(1.5),
            ty_px: Some(-2.25),
            rms_px: Some(0.03125),
            status: "ok",
            rois_used: Some(20),
            rois_rejected: Some(1),
            iterations: Some(3),
            angle_lsq_deg: Some(0.5),
            angle_wlsq_deg: None,
            angle_pairs_deg: Some(1.0),
            angle_pairs_se_deg: Some(0.0625),
            angle_pairs_w_deg: Some(-1.0),
            angle_pairs_w_se_deg: None,
            compute_us: Some(101.5),
            reason: "odd, \"quoted\" reason",
            latency_ms: Some(2.5),
        };
        let line = text(std::slice::from_ref(&row));
        assert_eq!(
            line,
            "12,3,2,-0.1250000,0.0001000,1.50000,-2.25000,0.03125,ok,20,1,3,0.5000000,,\
             1.0000000,0.0625000,-1.0000000,,101.5,\"odd, \"\"quoted\"\" reason\",2.500\n"
        );
        let mut r = csv::ReaderBuilder::new()
            .has_headers(false)
            .from_reader(line.as_bytes());
        let rec = r.records().next().unwrap().unwrap();
        let headers = header::<RotationRow<'static>>().unwrap();
        let back: RotationRow = rec.deserialize(Some(&headers)).unwrap();
        assert_eq!(back, row);
    }

    #[test]
    fn empty_cells_for_absent_and_non_finite_values() {
        let gap = RotationRow::dropped(5, None, "lost");
        assert_eq!(text(&[gap]), "5,,,,,,,,dropped,,,,,,,,,,,lost,\n");
        let m = EstimateMsg {
            sequence: 1,
            angle_deg: f64::NAN,
            angle_se_deg: f64::INFINITY,
            tx_px: 0.0,
            compute_us: 7.5,
            ..Default::default()
        };
        let ok = RotationRow::estimate(&m, Status::Ok, "", Some(f64::NAN));
        assert!(text(&[ok]).starts_with("1,0,0,,,0.00000,"));
        let bad = RotationRow::estimate(&m, Status::BadFrame, "why", Some(0.125));
        assert_eq!(
            text(&[bad]),
            "1,0,0,,,,,,bad_frame,0,0,0,,,,,,,7.5,why,0.125\n"
        );
    }
}
