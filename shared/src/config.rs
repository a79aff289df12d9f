//! The run configuration. A TOML file uses exactly the long names of the command-line
//! flags (`roi-size = 64`, `phases = 16`, ...); unknown or ill-typed keys are rejected with
//! the key's name. Flags given on the command line override the file.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid configuration: {0}")]
    Invalid(String),
}

/// Translation mode of the gradient method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// One linear step with the thesis's linear bias compensation.
    Thesis,
    /// Resample at the current estimate and repeat until the update is below 1e-4 px.
    #[default]
    Iterative,
}

/// Everything a run needs; one struct shared by the launcher and the three processes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields, default)]
pub struct Config {
    /// A directory of PNG/TIFF frames (file-name order) or a multi-page TIFF stack.
    pub replay: Option<PathBuf>,
    /// A V4L2 camera device such as /dev/video0.
    pub camera: Option<PathBuf>,
    /// Strobe phases per drive cycle (1 = a non-periodic recording, e.g. a calibration).
    pub phases: u32,
    /// Phase of the camera's first frame (camera: phase = (index + offset) mod phases).
    pub phase_offset: u32,
    /// Background (mirror) image for fixed-pattern-noise weights and flat-field correction.
    pub background: Option<PathBuf>,
    /// Mask image of the moving part in frame 0 (nonzero = moving).
    pub mask: Option<PathBuf>,
    /// Explicit ROI list (CSV or TOML with x, y, w, h) instead of tiling the mask.
    pub rois: Option<PathBuf>,
    /// ROI side in pixels (16..=256).
    pub roi_size: u32,
    /// Output folder.
    pub out: PathBuf,
    /// Replay pacing in frames per second (0 = as fast as possible).
    pub fps: f64,
    /// Replay the recording again and again (soak runs).
    #[serde(rename = "loop")]
    pub loop_replay: bool,
    /// Cycles in the running window estimate.
    pub window_cycles: u32,
    /// Gradient translation mode.
    pub mode: Mode,
    /// Divide frames by the normalised background before estimating. Unset = automatic:
    /// on when the background averages at least 4 exposures (a multi-page TIFF), off for a
    /// single exposure, whose own shot noise would become a static pattern (measured).
    pub flat_field: Option<bool>,
    /// Largest rotation the coarse stage searches, degrees.
    pub max_angle_deg: f64,
    /// Overwrite results already in `out`.
    pub force: bool,
    /// Seconds a process may go without a heartbeat (stuck, e.g. stopped with SIGSTOP)
    /// before the launcher ends the run naming it; longer than the slowest frame.
    pub stall_timeout: f64,
    /// Live view address (`host:port`); None = no live view. Loopback unless given.
    pub live: Option<String>,
    /// Cycles whose p-p and phase form the change alarms' baseline.
    pub baseline_cycles: u32,
    /// Command run once per change alarm (the event in `MV_ALARM_*` environment variables).
    pub on_alarm: Option<String>,
    /// Worker threads of the estimator; 0 = one per core. Results do not depend on it.
    pub threads: u32,
    /// Separate what stays still inside the mask (the substrate seen through the etch
    /// holes) from the moving plate, learnt from the first frames (one cycle, or the first
    /// 16 frames of a non-periodic recording); iterative mode.
    pub static_layer: bool,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            replay: None,
            camera: None,
            phases: 1,
            phase_offset: 0,
            background: None,
            mask: None,
            rois: None,
            roi_size: 64,
            out: PathBuf::from("out"),
            fps: 0.0,
            loop_replay: false,
            window_cycles: 10,
            mode: Mode::Iterative,
            flat_field: None,
            max_angle_deg: 6.0,
            force: false,
            stall_timeout: 10.0,
            live: None,
            baseline_cycles: 50,
            on_alarm: None,
            threads: 0,
            static_layer: true,
        }
    }
}

impl Config {
    /// Parses a TOML text; `origin` names the file in errors.
    pub fn from_toml_str(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| {
            // Name the line and its key: toml's message for an ill-typed value does not.
            let at = e.span().map(|sp| {
                let start = sp.start.min(text.len());
                let line_no = text[..start].matches('\n').count() + 1;
                let line = text.lines().nth(line_no - 1).unwrap_or("");
                let key = line.split('=').next().unwrap_or("").trim();
                if key.is_empty() || key.starts_with('[') {
                    format!(" (line {line_no})")
                } else {
                    format!(" (key `{key}`, line {line_no})")
                }
            });
            ConfigError::Parse {
                path: origin.to_path_buf(),
                message: e.message().trim_end().to_string() + &at.unwrap_or_default(),
            }
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads and validates a TOML config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// The TOML text of this configuration (what the launcher hands to its children).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a Config always serialises")
    }

    /// Checks the values that do not depend on the recording.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.stall_timeout.is_finite() && self.stall_timeout >= 0.5) {
            return Err(ConfigError::Invalid(format!(
                "stall-timeout = {} (must be at least 0.5 s)",
                self.stall_timeout
            )));
        }
        if self.baseline_cycles < 3 {
            return Err(ConfigError::Invalid(format!(
                "baseline-cycles = {} (must be at least 3)",
                self.baseline_cycles
            )));
        }
        if self.phases == 0 || self.phases > 64 {
            return Err(ConfigError::Invalid(format!(
                "phases = {} (must be 1..=64)",
                self.phases
            )));
        }
        if self.phases == 2 {
            return Err(ConfigError::Invalid(
                "phases = 2: harmonics need at least 3 phases per cycle; use phases = 1 for a \
                 non-periodic recording (e.g. a calibration series)"
                    .into(),
            ));
        }
        if self.phase_offset >= self.phases {
            return Err(ConfigError::Invalid(format!(
                "phase-offset = {} (must be below phases = {})",
                self.phase_offset, self.phases
            )));
        }
        if !(16..=256).contains(&self.roi_size) {
            return Err(ConfigError::Invalid(format!(
                "roi-size = {} (must be 16..=256)",
                self.roi_size
            )));
        }
        if !(self.fps >= 0.0 && self.fps.is_finite()) {
            return Err(ConfigError::Invalid(format!(
                "fps = {} (must be >= 0)",
                self.fps
            )));
        }
        if self.threads > 1024 {
            return Err(ConfigError::Invalid(format!(
                "threads = {} (at most 1024; 0 = one per core)",
                self.threads
            )));
        }
        if self.window_cycles == 0 {
            return Err(ConfigError::Invalid("window-cycles must be >= 1".into()));
        }
        if !(self.max_angle_deg > 0.0 && self.max_angle_deg <= 45.0) {
            return Err(ConfigError::Invalid(format!(
                "max-angle-deg = {} (must be in (0, 45])",
                self.max_angle_deg
            )));
        }
        if self.replay.is_some() && self.camera.is_some() {
            return Err(ConfigError::Invalid(
                "give either replay or camera, not both".into(),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_the_flag_names() {
        let c = Config::from_toml_str(
            "phases = 16\nroi-size = 48\nloop = true\nmode = \"thesis\"\nwindow-cycles = 4\n",
            Path::new("x.toml"),
        )
        .unwrap();
        assert_eq!(c.phases, 16);
        assert_eq!(c.roi_size, 48);
        assert!(c.loop_replay);
        assert_eq!(c.mode, Mode::Thesis);
        assert_eq!(c.window_cycles, 4);
    }

    #[test]
    fn unknown_key_is_rejected_with_its_name() {
        let e = Config::from_toml_str("roi_sise = 3\n", Path::new("bad.toml")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("roi_sise"), "{msg}");
        assert!(msg.contains("bad.toml"), "{msg}");
    }

    #[test]
    fn ill_typed_key_is_rejected() {
        let e = Config::from_toml_str("fps = 5\nphases = \"sixteen\"\n", Path::new("c.toml"))
            .unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("c.toml") && msg.contains("`phases`") && msg.contains("line 2"),
            "{msg}"
        );
    }

    #[test]
    fn out_of_range_values_are_rejected() {
        assert!(Config::from_toml_str("roi-size = 8\n", Path::new("c")).is_err());
        assert!(Config::from_toml_str("phases = 0\n", Path::new("c")).is_err());
        let two = Config::from_toml_str("phases = 2\n", Path::new("c")).unwrap_err();
        assert!(two.to_string().contains("at least 3"), "{two}");
        assert!(Config::from_toml_str("phases = 1\n", Path::new("c")).is_ok());
        assert!(Config::from_toml_str("phases = 3\n", Path::new("c")).is_ok());
        assert!(Config::from_toml_str("phases = 4\nphase-offset = 4\n", Path::new("c")).is_err());
    }

    #[test]
    fn round_trips_through_toml() {
        let c = Config {
            phases: 8,
            replay: Some("rec".into()),
            ..Default::default()
        };
        let back = Config::from_toml_str(&c.to_toml(), Path::new("t")).unwrap();
        assert_eq!(back, c);
    }

    mod fuzz {
        use super::*;
        use proptest::prelude::*;

        const KNOWN: [&str; 16] = [
            "replay",
            "camera",
            "phases",
            "phase-offset",
            "background",
            "mask",
            "rois",
            "roi-size",
            "out",
            "fps",
            "loop",
            "window-cycles",
            "mode",
            "flat-field",
            "max-angle-deg",
            "force",
        ];

        proptest! {
            #[test]
            fn arbitrary_text_never_panics(s in "\\PC{0,300}") {
                let _ = Config::from_toml_str(&s, Path::new("fuzz.toml"));
            }

            #[test]
            fn arbitrary_assignments_never_panic(
                k in prop::sample::select(KNOWN.to_vec()),
                v in prop_oneof![
                    Just("1".to_string()), Just("-1".to_string()), Just("1e308".to_string()),
                    Just("nan".to_string()), Just("\"x\"".to_string()), Just("true".to_string()),
                    Just("[1, 2]".to_string()), Just("{ a = 1 }".to_string()),
                    "-?[0-9]{1,12}", "-?[0-9]{1,4}\\.[0-9]{1,4}",
                ],
            ) {
                let _ = Config::from_toml_str(&format!("{k} = {v}\n"), Path::new("fuzz.toml"));
            }

            #[test]
            fn unknown_keys_are_rejected_by_name(k in "[a-z][a-z_]{2,14}") {
                prop_assume!(!KNOWN.contains(&k.as_str()));
                let e = Config::from_toml_str(&format!("{k} = 1\n"), Path::new("fuzz.toml")).unwrap_err();
                prop_assert!(e.to_string().contains(&k), "{}", e);
            }
        }
    }
}
