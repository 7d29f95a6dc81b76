//! The run configuration: one TOML file, every section optional (missing keys take the
//! defaults below), unknown keys rejected by name. `trms config` prints the defaults as a
//! starting point.
//!
//! The gains are defaults tuned on the default parameter set with the sensor model in the
//! loop (4096-count encoders, rates from Levant differentiators, 1 kHz, one-sample delay); see
//! the README's "Tuning" section for how.

use crate::adapt::AdaptConfig;
use crate::axes::Axes;
use crate::control::{ActuatorLimits, PidConfig, SmcConfig, SmdoSmcConfig};
use crate::model::Model;
use crate::observer::ObserverConfig;
use crate::params::{Params, ParamsError, ParamsOverride};
use crate::plan::PlanConfig;
use crate::plant::{Faults, SensorConfig};
use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// RK4 sub-steps of the simulated plant per control period.
    pub plant_substeps: u32,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            plant_substeps: 1,
        }
    }
}

impl LoopConfig {
    pub fn dt(&self) -> f64 {
        1.0 / self.rate_hz
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReferenceConfig {
    /// Bandwidth of the third-order prefilter for square waves and set-points, rad/s.
    pub prefilter_omega_rad_s: Axes<f64>,
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        Self {
            prefilter_omega_rad_s: Axes::new(2.0, 4.0),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IndexConfig {
    /// Sample period of the paper's error and control indices, s.
    pub sample_period_s: f64,
    /// Window after the start and after each reference step ignored by "max error settled".
    pub settle_window_s: f64,
}

impl Default for IndexConfig {
    fn default() -> Self {
        Self {
            sample_period_s: 0.05,
            settle_window_s: 5.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The simulated truth: what the plant integrates.
    pub plant: Params,
    /// What the observer and the controller believe, where it differs from `[plant]` (keys it
    /// does not set are `[plant]`'s): model mismatch as an input.
    pub model: ParamsOverride,
    #[serde(rename = "loop")]
    pub loop_: LoopConfig,
    pub sensor: SensorConfig,
    /// Faults added to (or replacing) the scenario's own.
    pub faults: Faults,
    pub observer: ObserverConfig,
    pub actuator: ActuatorLimits,
    pub reference: ReferenceConfig,
    /// The feed-forward plan through the rotor lag (SMDO-SMC).
    pub plan: PlanConfig,
    /// The rotors' thrust gain estimated on line (with the plan).
    pub adapt: AdaptConfig,
    pub smdo_smc: SmdoSmcConfig,
    pub pid: PidConfig,
    pub smc: SmcConfig,
    pub indices: IndexConfig,
}

/// The section's error is part of the message, not a `source()`: printed as a chain (anyhow's
/// `{:#}`), a source would repeat it.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("{0}")]
    Parse(String),
    #[error("plant: {0}")]
    Params(ParamsError),
    #[error("model: {0}")]
    ModelParams(ParamsError),
    #[error("{key}: {reason}")]
    Invalid { key: &'static str, reason: String },
}

impl From<ParamsError> for ConfigError {
    fn from(e: ParamsError) -> Self {
        ConfigError::Params(e)
    }
}

fn invalid(key: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key,
        reason: reason.into(),
    }
}

fn positive(key: &'static str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            key,
            format!("must be positive and finite, got {v}"),
        ))
    }
}

fn positive_axes(key: &'static str, v: Axes<f64>) -> Result<(), ConfigError> {
    positive(key, v.h)?;
    positive(key, v.v)
}

impl Config {
    /// Parses and validates; nothing should run on a config this rejects.
    pub fn from_toml_str(s: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(s).map_err(|e| {
            ConfigError::Parse(e.message().trim().replace('\n', "; ") + &location(s, e.span()))
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("config serialises")
    }

    /// The same configuration with the paper's SMDO-SMC in place of this project's: no plan
    /// (the prefiltered reference), the paper's observer (Levant rates, rotor reactions left
    /// to the SMDO) and its gains. What `trms tables` shows as `smdo-smc-paper`.
    pub fn with_paper_law(&self) -> Config {
        Config {
            observer: ObserverConfig::paper(),
            smdo_smc: SmdoSmcConfig::paper(),
            plan: PlanConfig {
                enabled: false,
                ..self.plan
            },
            adapt: AdaptConfig {
                enabled: false,
                ..self.adapt
            },
            ..*self
        }
    }

    /// The truth: the model the simulated plant integrates (`[plant]`).
    pub fn model(&self) -> Result<Model, ConfigError> {
        Ok(Model::new(self.plant)?)
    }

    /// The parameters the observer and the controller use: `[model]` over `[plant]`.
    pub fn controller_params(&self) -> Params {
        self.model.apply(&self.plant)
    }

    /// The model the observer and the controller use (`[model]` over `[plant]`).
    pub fn controller_model(&self) -> Result<Model, ConfigError> {
        Model::new(self.controller_params()).map_err(ConfigError::ModelParams)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.plant.validate()?;
        self.controller_params()
            .validate()
            .map_err(ConfigError::ModelParams)?;
        positive("loop.rate_hz", self.loop_.rate_hz)?;
        if self.loop_.plant_substeps == 0 {
            return Err(invalid("loop.plant_substeps", "must be at least 1"));
        }
        let dt = self.loop_.dt();
        let every = self.indices.sample_period_s / dt;
        positive("indices.sample_period_s", self.indices.sample_period_s)?;
        if (every - every.round()).abs() > 1e-6 || every.round() < 1.0 {
            return Err(invalid(
                "indices.sample_period_s",
                format!(
                    "must be a whole number of control periods ({dt} s), got {}",
                    self.indices.sample_period_s
                ),
            ));
        }
        if !(self.indices.settle_window_s.is_finite() && self.indices.settle_window_s >= 0.0) {
            return Err(invalid(
                "indices.settle_window_s",
                "must be a non-negative number",
            ));
        }
        if self.sensor.encoder_ppr == 0 {
            return Err(invalid(
                "sensor.encoder_ppr",
                "must be at least 1 count per revolution (for unquantized angles, set sensor.ideal = true)",
            ));
        }
        if !self.sensor.noise_std_rad.is_finite() || self.sensor.noise_std_rad < 0.0 {
            return Err(invalid(
                "sensor.noise_std_rad",
                "must be a non-negative number",
            ));
        }
        let o = &self.observer;
        positive_axes("observer.rate_lipschitz", o.rate_lipschitz)?;
        positive_axes(
            "observer.rate_observer_bandwidth_rad_s",
            o.rate_observer_bandwidth_rad_s,
        )?;
        positive_axes(
            "observer.rate_observer_start_bandwidth_rad_s",
            o.rate_observer_start_bandwidth_rad_s,
        )?;
        if !(o.rate_observer_start_s.is_finite()
            && (0.0..=3600.0).contains(&o.rate_observer_start_s))
        {
            return Err(invalid(
                "observer.rate_observer_start_s",
                format!("must be in [0, 3600] s, got {}", o.rate_observer_start_s),
            ));
        }
        positive_axes("observer.smdo_k1", o.smdo_k1)?;
        positive_axes("observer.smdo_gamma_s", o.smdo_gamma_s)?;
        let a = &self.actuator;
        for (key, lo, hi) in [
            ("actuator (h)", a.duty_min.h, a.duty_max.h),
            ("actuator (v)", a.duty_min.v, a.duty_max.v),
        ] {
            if !(lo.is_finite() && hi.is_finite() && -1.0 <= lo && lo < hi && hi <= 1.0) {
                return Err(invalid(
                    key,
                    format!("need -1 <= duty_min < duty_max <= 1, got [{lo}, {hi}]"),
                ));
            }
        }
        positive("actuator.j1_min", a.j1_min)?;
        if !(a.cos_pitch_min > 0.0 && a.cos_pitch_min <= 1.0) {
            return Err(invalid("actuator.cos_pitch_min", "must be in (0, 1]"));
        }
        positive_axes(
            "reference.prefilter_omega_rad_s",
            self.reference.prefilter_omega_rad_s,
        )?;
        self.validate_plan()?;
        self.validate_adapt()?;
        let s = &self.smdo_smc;
        positive_axes("smdo_smc.delta1_filter_rad_s", s.delta1_filter_rad_s)?;
        positive_axes("smdo_smc.lambda", s.lambda)?;
        positive_axes("smdo_smc.k2", s.k2)?;
        positive_axes("smdo_smc.k3", s.k3)?;
        positive_axes("smdo_smc.delta1_lipschitz", s.delta1_lipschitz)?;
        for (key, v) in [
            ("smdo_smc.cross_weight", s.cross_weight),
            ("smdo_smc.reaction_decoupling_s", s.reaction_decoupling_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    key,
                    format!("must be a non-negative number, got {v}"),
                ));
            }
        }
        positive(
            "smdo_smc.reaction_decoupling_fade_rad",
            s.reaction_decoupling_fade_rad,
        )?;
        let p = &self.pid;
        for (key, v) in [("pid.kp", p.kp), ("pid.ki", p.ki), ("pid.kd", p.kd)] {
            if !(v.is_finite() && v.h >= 0.0 && v.v >= 0.0) {
                return Err(invalid(key, "gains must be non-negative numbers"));
            }
        }
        positive_axes("pid.derivative_filter_rad_s", p.derivative_filter_rad_s)?;
        positive_axes("smc.lambda", self.smc.lambda)?;
        positive_axes("smc.k", self.smc.k)?;
        positive_axes("smc.k3", self.smc.k3)?;
        positive_axes("smc.delta1_lipschitz", self.smc.delta1_lipschitz)?;
        let f = &self.faults;
        for (key, l) in [
            ("faults.main_thrust_loss", f.main_thrust_loss),
            ("faults.tail_thrust_loss", f.tail_thrust_loss),
        ] {
            if let Some(l) = l {
                if !(0.0..=1.0).contains(&l.loss) {
                    return Err(invalid(
                        key,
                        format!("loss must be in [0, 1], got {}", l.loss),
                    ));
                }
                window(key, l.start_s, l.end_s)?;
            }
        }
        for (key, l) in [
            ("faults.pitch_load", f.pitch_load),
            ("faults.yaw_load", f.yaw_load),
        ] {
            if let Some(l) = l {
                if !l.torque_nm.is_finite() {
                    return Err(invalid(key, "torque_nm must be finite"));
                }
                window(key, l.start_s, l.end_s)?;
            }
        }
        Ok(())
    }
}

impl Config {
    fn validate_adapt(&self) -> Result<(), ConfigError> {
        let a = &self.adapt;
        positive_axes("adapt.memory_s", a.memory_s)?;
        positive_axes("adapt.prior", a.prior)?;
        positive("adapt.fit_filter_s", a.fit_filter_s)?;
        if !(a.settle_s.is_finite() && a.settle_s >= 0.0) {
            return Err(invalid(
                "adapt.settle_s",
                "must be a finite number of seconds >= 0",
            ));
        }
        let around_one = a.gain_min > 0.0 && a.gain_min <= 1.0 && a.gain_max >= 1.0;
        if !(around_one && a.gain_max.is_finite()) {
            return Err(invalid(
                "adapt.gain_min",
                format!(
                    "gain_min..gain_max must be a finite range around 1 with gain_min > 0, got {}..{}",
                    a.gain_min, a.gain_max
                ),
            ));
        }
        Ok(())
    }

    fn validate_plan(&self) -> Result<(), ConfigError> {
        let p = &self.plan;
        positive("plan.block_s", p.block_s)?;
        let ticks = p.block_s / self.loop_.dt();
        if (ticks - ticks.round()).abs() > 1e-6 || (ticks.round() as usize) < p.units() {
            return Err(invalid(
                "plan.block_s",
                format!(
                    "must be a whole number of control periods and at least {} of them (one \
                     per unit of an iteration), got {} s",
                    p.units(),
                    p.block_s
                ),
            ));
        }
        for (key, v) in [
            ("plan.angle_weight", p.angle_weight),
            ("plan.duty_rate_weight", p.duty_rate_weight),
            (
                "plan.recovery_duty_rate_weight",
                p.recovery_duty_rate_weight,
            ),
        ] {
            positive_axes(key, v)?;
        }
        positive("plan.angle_floor_rad", p.angle_floor_rad)?;
        if !(p.resync_threshold_rad.is_finite() && p.resync_threshold_rad >= 0.0) {
            return Err(invalid(
                "plan.resync_threshold_rad",
                "must be a non-negative number (0: never)",
            ));
        }
        if !(p.resync_holdoff_s.is_finite() && p.resync_holdoff_s >= 0.0) {
            return Err(invalid(
                "plan.resync_holdoff_s",
                "must be a non-negative number",
            ));
        }
        positive("plan.duty_floor", p.duty_floor)?;
        if p.qp_iterations == 0 {
            return Err(invalid("plan.qp_iterations", "must be at least 1"));
        }
        if p.gauss_newton_steps == 0 {
            return Err(invalid("plan.gauss_newton_steps", "must be at least 1"));
        }
        if p.new_plan_steps == 0 {
            return Err(invalid("plan.new_plan_steps", "must be at least 1"));
        }
        if !(p.new_plan_s.is_finite() && p.new_plan_s >= 0.0) {
            return Err(invalid(
                "plan.new_plan_s",
                "must be a non-negative number (0: never)",
            ));
        }
        Ok(())
    }
}

fn window(key: &'static str, start: f64, end: Option<f64>) -> Result<(), ConfigError> {
    if !(start.is_finite() && start >= 0.0) {
        return Err(invalid(key, "start_s must be a non-negative number"));
    }
    match end {
        Some(e) if !(e.is_finite() && e > start) => {
            Err(invalid(key, "end_s must be after start_s"))
        }
        _ => Ok(()),
    }
}

/// " at line L" for a parse error span.
fn location(src: &str, span: Option<std::ops::Range<usize>>) -> String {
    match span {
        Some(r) => format!(
            " (line {})",
            src[..r.start.min(src.len())].matches('\n').count() + 1
        ),
        None => String::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The message and its chain of sources, joined as anyhow's `{:#}` prints them.
    fn chain(e: &dyn std::error::Error) -> String {
        let mut s = e.to_string();
        let mut cur = e.source();
        while let Some(c) = cur {
            s += &format!(": {c}");
            cur = c.source();
        }
        s
    }

    #[test]
    fn a_bad_parameter_is_named_once_in_the_printed_chain() {
        for text in ["[plant]\nm_mr = -1\n", "[model]\nm_mr = -1\n"] {
            let e = Config::from_toml_str(text).unwrap_err();
            let printed = chain(&e);
            assert_eq!(printed.matches("must be positive").count(), 1, "{printed}");
            assert!(printed.contains("m_mr"), "{printed}");
        }
    }

    #[test]
    fn empty_file_is_the_default() {
        assert_eq!(Config::from_toml_str("").unwrap(), Config::default());
    }

    #[test]
    fn defaults_roundtrip() {
        let s = Config::default().to_toml_string();
        assert_eq!(Config::from_toml_str(&s).unwrap(), Config::default());
    }

    #[test]
    fn partial_override() {
        let c = Config::from_toml_str("[plant]\nt_mr = 0.8921\n").unwrap();
        assert_eq!(c.plant.t_mr, 0.8921);
        assert_eq!(c.plant.t_tr, Params::default().t_tr);
    }

    #[test]
    fn unknown_key_is_named() {
        let e = Config::from_toml_str("[plant]\nl_mm = 0.3\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("l_mm"), "{e}");
        assert!(e.contains("line 2"), "{e}");
        let e = Config::from_toml_str("[plnat]\n").unwrap_err().to_string();
        assert!(e.contains("plnat"), "{e}");
    }

    #[test]
    fn non_positive_parameters_rejected() {
        for (src, key) in [
            ("[plant]\nl_m = -0.24\n", "l_m"),
            ("[plant]\nm_mr = 0.0\n", "m_mr"),
            ("[plant]\nt_tr = 0\n", "t_tr"),
            ("[plant]\nf_v = -1.0\n", "f_v"),
            ("[loop]\nrate_hz = 0\n", "loop.rate_hz"),
            ("[sensor]\nencoder_ppr = 0\n", "sensor.encoder_ppr"),
            ("[plan]\nblock_s = 0.01\n", "plan.block_s"),
            ("[plan]\nblock_s = 0.1005\n", "plan.block_s"),
            ("[model]\nt_mr = -1.0\n", "model: parameter `t_mr`"),
            ("[model]\nt_mrr = 1.0\n", "t_mrr"),
            ("[loop]\nrate_hz = 1234\n", "indices.sample_period_s"),
            (
                "[observer]\nsmdo_gamma_s = { h = 0.05, v = -1 }\n",
                "observer.smdo_gamma_s",
            ),
            (
                "[actuator]\nduty_max = { h = 1.5, v = 1.0 }\n",
                "actuator (h)",
            ),
            (
                "[smdo_smc]\nreaction_decoupling_s = -1\n",
                "smdo_smc.reaction_decoupling_s",
            ),
            (
                "[smdo_smc]\nreaction_decoupling_fade_rad = 0\n",
                "smdo_smc.reaction_decoupling_fade_rad",
            ),
            (
                "[observer]\nrate_observer_start_s = -0.5\n",
                "observer.rate_observer_start_s",
            ),
            (
                "[observer]\nrate_observer_start_s = nan\n",
                "observer.rate_observer_start_s",
            ),
            (
                "[observer]\nrate_observer_start_bandwidth_rad_s = { h = 8, v = 0 }\n",
                "observer.rate_observer_start_bandwidth_rad_s",
            ),
            (
                "[faults.main_thrust_loss]\nloss = 1.5\nstart_s = 1\n",
                "faults.main_thrust_loss",
            ),
        ] {
            let e = Config::from_toml_str(src).unwrap_err().to_string();
            assert!(e.contains(key), "{src}: {e}");
        }
    }

    #[test]
    fn the_model_section_overrides_the_plant_for_the_controller_only() {
        let c = Config::from_toml_str("[plant]\nt_mr = 1.2\n[model]\nt_mr = 1.5\nf_v = 0.01\n")
            .unwrap();
        assert_eq!(c.model().unwrap().p.t_mr, 1.2);
        let m = c.controller_model().unwrap();
        assert_eq!((m.p.t_mr, m.p.f_v), (1.5, 0.01));
        assert_eq!(m.p.t_tr, Params::default().t_tr);
        // Without [model] the controller believes the truth.
        let c = Config::from_toml_str("[plant]\nt_mr = 1.2\n").unwrap();
        assert_eq!(c.controller_model().unwrap(), c.model().unwrap());
        // And the section round-trips.
        let c = Config::from_toml_str("[model]\nkbal = 0.001\n").unwrap();
        assert_eq!(Config::from_toml_str(&c.to_toml_string()).unwrap(), c);
    }

    #[test]
    fn bad_adapt_settings_are_rejected_by_name() {
        for (text, key) in [
            ("[adapt]\ngain_min = 1.1\n", "adapt.gain_min"),
            ("[adapt]\ngain_max = inf\n", "adapt.gain_min"),
            (
                "[adapt]\nmemory_s = { h = 0.0, v = 10.0 }\n",
                "adapt.memory_s",
            ),
            ("[adapt]\nprior = { h = 1.0, v = -1.0 }\n", "adapt.prior"),
            ("[adapt]\nfit_filter_s = nan\n", "adapt.fit_filter_s"),
            ("[adapt]\nsettle_s = -1.0\n", "adapt.settle_s"),
        ] {
            let e = Config::from_toml_str(text).unwrap_err().to_string();
            assert!(e.starts_with(key), "{text:?}: {e}");
        }
        assert!(Config::from_toml_str("[adapt]\nenabled = false\n").is_ok());
    }

    /// `configs/default.toml` says it is the built-in defaults: it must stay exactly that.
    #[test]
    fn the_shipped_default_file_is_the_built_in_default() {
        let text = include_str!("../../../configs/default.toml");
        let shipped = Config::from_toml_str(text).unwrap().to_toml_string();
        let built_in = Config::default().to_toml_string();
        let diff = shipped.lines().zip(built_in.lines()).find(|(a, b)| a != b);
        assert!(
            shipped == built_in,
            "configs/default.toml differs from the built-in defaults (first difference: {diff:?}); \
             regenerate it with `trms config`"
        );
    }

    /// `configs/paper.toml` says it is what `trms tables` runs as the paper's law
    /// ([`Config::with_paper_law`]): a default that moves must not split the two.
    #[test]
    fn the_shipped_paper_file_is_the_paper_law() {
        let text = include_str!("../../../configs/paper.toml");
        let shipped = Config::from_toml_str(text).unwrap().to_toml_string();
        let paper = Config::default().with_paper_law().to_toml_string();
        let diff = shipped.lines().zip(paper.lines()).find(|(a, b)| a != b);
        assert!(
            shipped == paper,
            "configs/paper.toml differs from Config::with_paper_law (first difference: {diff:?})"
        );
    }

    #[test]
    fn polynomial_too_long_rejected() {
        let e = Config::from_toml_str("[plant]\np_v1 = [1,2,3,4,5,6,7,8,9]\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("polynomial"), "{e}");
    }
}
