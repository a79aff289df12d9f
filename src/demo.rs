//! `microvision synth` (the core's analytic generator) and `microvision demo` (synthesize a
//! sinusoidal recording, run the whole pipeline on it, compare with the truth).

use crate::launch::{self, Outcome};
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use synth::{Format, Recording, Scenario, SynthConfig};

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ScenarioArg {
    /// Frame 0 then 10 irregularly ordered angles within +/-1 degree (phases = 1).
    Calibration,
    /// Like calibration over +/-5 degrees.
    LargeAngles,
    /// 16 phases x 4 cycles of a 0.4291 degree p-p resonance with a small 2nd harmonic.
    Sinusoid,
    /// 200 cycles x 16 phases with drift and a 15% amplitude drop at cycle 120.
    LongRun,
    /// +/-5 degrees of a plate whose hole rows and comb run past both sides of the frame,
    /// pivot outside the frame (periodic structure at large motion).
    WidePeriodic,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FormatArg {
    Png,
    Tiff,
    Both,
}

#[derive(Args, Debug, Clone)]
pub struct SynthArgs {
    /// Output folder (frames/, frames.tiff, background.png, mask.png, truth.csv, ...).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "sinusoid")]
    pub scenario: ScenarioArg,
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Cycles (sinusoid, long-run).
    #[arg(long)]
    pub cycles: Option<u32>,
    /// Phases per cycle (sinusoid, long-run).
    #[arg(long)]
    pub phases: Option<u32>,
    /// Peak-to-peak of the resonance's fundamental, degrees (sinusoid, long-run; default
    /// 0.4291, the thesis resonance).
    #[arg(long)]
    pub pp_deg: Option<f64>,
    /// Render the wide periodic plate of `wide-periodic` (hole rows and comb past both
    /// sides of the frame, pivot outside it) with the motion of any scenario.
    #[arg(long)]
    pub wide_plate: bool,
    /// Render without temporal noise and fixed-pattern noise.
    #[arg(long)]
    pub no_noise: bool,
    #[arg(long, value_enum, default_value = "png")]
    pub format: FormatArg,
    /// Substrate seen through the etch holes: in-focus (hole-scale texture with the plate
    /// grain's contrast, as on real devices; the default), faint (low-frequency) or uniform.
    #[arg(long, value_enum, default_value = "in-focus")]
    pub substrate: SubstrateArg,
    /// Override one scene or optics parameter, `NAME=VALUE` (repeatable; VALUE in JSON, e.g.
    /// `--scene um_per_px=0.3 --scene hole_pitch_um=8 --scene pivot_frac=[-0.3,0.5]`), after
    /// `--substrate`. The names are the fields of `scene` in the recording's `scene.json`.
    #[arg(long = "scene", value_name = "NAME=VALUE")]
    pub scene: Vec<String>,
    /// Override one camera parameter, `NAME=VALUE` (repeatable; VALUE in JSON, e.g.
    /// `--camera full_well_e=2500 --camera prnu=0.03 --camera dust_spots=15`). The names are
    /// the fields of `camera` in the recording's `scene.json`.
    #[arg(long = "camera", value_name = "NAME=VALUE")]
    pub camera: Vec<String>,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq)]
pub enum SubstrateArg {
    Faint,
    InFocus,
    Uniform,
}

#[derive(Args, Debug, Clone)]
pub struct DemoArgs {
    /// Folder for the recording (DIR/recording) and the results (DIR/results).
    #[arg(long, default_value = "microvision-demo")]
    pub out: PathBuf,
    /// Overwrite an earlier demo's results.
    #[arg(long)]
    pub force: bool,
}

pub fn scenario(a: &SynthArgs) -> Scenario {
    let mut s = match a.scenario {
        ScenarioArg::Calibration => Scenario::calibration(),
        ScenarioArg::LargeAngles => Scenario::large_angles(),
        ScenarioArg::Sinusoid => Scenario::sinusoid(),
        ScenarioArg::LongRun => Scenario::long_run(),
        ScenarioArg::WidePeriodic => Scenario::large_angles(),
    };
    match &mut s {
        Scenario::Sinusoid {
            phases,
            cycles,
            wave,
        }
        | Scenario::LongRun {
            phases,
            cycles,
            wave,
            ..
        } => {
            if let Some(c) = a.cycles {
                *cycles = c;
            }
            if let Some(p) = a.phases {
                *phases = p;
            }
            if let Some(pp) = a.pp_deg {
                wave.pp_deg = pp;
            }
        }
        _ => {}
    }
    s
}

pub fn synth(a: SynthArgs) -> Result<Recording> {
    let base = match a.scenario {
        _ if a.wide_plate => SynthConfig::wide_periodic(),
        ScenarioArg::WidePeriodic => SynthConfig::wide_periodic(),
        _ => SynthConfig::default(),
    };
    let scene = match a.substrate {
        SubstrateArg::InFocus => base.scene.clone().with_in_focus_substrate(),
        SubstrateArg::Faint => base.scene.clone().with_faint_substrate(),
        SubstrateArg::Uniform => base.scene.clone(),
    };
    let scene = with_overrides(scene, &a.scene, "scene")?;
    let camera = with_overrides(base.camera.clone(), &a.camera, "camera")?;
    let cfg = SynthConfig {
        width: a.width,
        height: a.height,
        scenario: scenario(&a),
        seed: a.seed,
        noise: !a.no_noise,
        fpn: !a.no_noise,
        substrate_texture: base.substrate_texture && a.substrate != SubstrateArg::Uniform,
        scene,
        camera,
        ..base
    };
    let rec = Recording::new(cfg).context("invalid synthetic recording")?;
    let format = match a.format {
        FormatArg::Png => Format::Png,
        FormatArg::Tiff => Format::Tiff,
        FormatArg::Both => Format::Both,
    };
    rec.write(&a.out, format)
        .with_context(|| format!("cannot write the recording into {}", a.out.display()))?;
    eprintln!(
        "microvision synth: {} frames of {}x{} into {}",
        rec.frame_count(),
        rec.width(),
        rec.height(),
        a.out.display()
    );
    Ok(rec)
}

/// `params` with each `NAME=VALUE` of `overrides` set (VALUE parsed as JSON); `flag` names
/// the option (and the part of `scene.json`) in the errors.
fn with_overrides<T: serde::Serialize + serde::de::DeserializeOwned>(
    params: T,
    overrides: &[String],
    flag: &str,
) -> Result<T> {
    if overrides.is_empty() {
        return Ok(params);
    }
    let mut v = serde_json::to_value(&params)?;
    let fields = v.as_object_mut().expect("the parameters are a JSON object");
    for o in overrides {
        let Some((name, value)) = o.split_once('=') else {
            bail!("--{flag} {o}: expected NAME=VALUE");
        };
        let value: serde_json::Value = serde_json::from_str(value)
            .with_context(|| format!("--{flag} {o}: VALUE is not JSON"))?;
        match fields.get_mut(name) {
            Some(slot) => *slot = value,
            None => bail!(
                "--{flag} {o}: no {flag} parameter {name:?}; the parameters are {}",
                fields.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        }
    }
    serde_json::from_value(v).with_context(|| format!("--{flag}: a value has the wrong type"))
}

pub fn demo(a: DemoArgs) -> Result<Outcome> {
    let rec_dir = a.out.join("recording");
    let results = a.out.join("results");
    let rec = synth(SynthArgs {
        out: rec_dir.clone(),
        scenario: ScenarioArg::Sinusoid,
        width: 640,
        height: 480,
        seed: 1,
        cycles: Some(4),
        phases: Some(16),
        pp_deg: None,
        wide_plate: false,
        no_noise: false,
        scene: Vec::new(),
        camera: Vec::new(),
        format: FormatArg::Png,
        substrate: SubstrateArg::Faint,
    })?;
    let cfg = shared::Config {
        replay: Some(rec_dir.join("frames")),
        phases: 16,
        background: Some(rec_dir.join("background_stack.tiff")),
        mask: Some(rec_dir.join("mask.png")),
        out: results.clone(),
        force: a.force,
        ..shared::Config::default()
    };
    let outcome = launch::run_config(&cfg)?;
    // compare harmonics.csv with the truth
    let mut rd = csv::Reader::from_path(results.join("harmonics.csv"))?;
    let truth = rec.truth_harmonics();
    let mut worst = 0.0f64;
    let mut cycles = 0usize;
    for r in rd.records() {
        let r = r?;
        let (cycle, k, pp): (u32, u32, f64) = (r[0].parse()?, r[1].parse()?, r[2].parse()?);
        if k == 1
            && let Some(t) = truth.iter().find(|t| t.cycle == cycle && t.harmonic == k)
        {
            let e = (pp - t.pp_deg).abs() * 1000.0;
            worst = worst.max(e);
            cycles += 1;
            println!(
                "cycle {cycle}: p-p {pp:.5} deg, truth {:.5} deg, error {e:.3} millidegrees",
                t.pp_deg
            );
        }
    }
    // a cycle with a frame not measured has no harmonics: say so, never a worst of 0
    let expected = truth.iter().filter(|t| t.harmonic == 1).count();
    if cycles < expected {
        bail!(
            "demo: only {cycles} of {expected} cycles were measured whole; see {}",
            results.join("rotation.csv").display()
        );
    }
    println!(
        "demo: worst p-p error {worst:.3} millidegrees over {cycles} cycles; results in {}",
        results.display()
    );
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    use super::with_overrides;
    use synth::{CameraParams, SceneParams};

    #[test]
    fn scene_overrides_set_fields_and_name_the_wrong_ones() {
        let base = SceneParams::default();
        let s = with_overrides(
            base.clone(),
            &["um_per_px=0.3".into(), "pivot_frac=[0.5,0.4]".into()],
            "scene",
        )
        .unwrap();
        assert_eq!(s.um_per_px, 0.3);
        assert_eq!(s.pivot_frac, [0.5, 0.4]);
        assert_eq!(s.hole_pitch_um, base.hole_pitch_um);
        let e = with_overrides(base.clone(), &["hole_pitch=8".into()], "scene").unwrap_err();
        assert!(e.to_string().contains("hole_pitch_um"), "{e}");
        assert!(with_overrides(base.clone(), &["um_per_px".into()], "scene").is_err());
        assert!(with_overrides(base, &["um_per_px=\"a\"".into()], "scene").is_err());
    }

    #[test]
    fn camera_overrides_set_fields_and_name_the_wrong_ones() {
        let base = CameraParams::default();
        let c = with_overrides(
            base.clone(),
            &["full_well_e=2500".into(), "dust_depth=[0.1,0.3]".into()],
            "camera",
        )
        .unwrap();
        assert_eq!(c.full_well_e, 2500.0);
        assert_eq!(c.dust_depth, [0.1, 0.3]);
        assert_eq!(c.prnu, base.prnu);
        let e = with_overrides(base.clone(), &["um_per_px=0.3".into()], "camera").unwrap_err();
        assert!(
            e.to_string().contains("--camera") && e.to_string().contains("prnu"),
            "{e}"
        );
        assert!(with_overrides(base, &["dust_spots=-1".into()], "camera").is_err());
    }
}
