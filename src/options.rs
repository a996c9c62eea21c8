//! The options of every stage in one typed, validated struct, read from a TOML file
//! (`--config`, and the `config.toml` each work directory keeps) and from command-line flags.
//! Each stage stores the part it uses in its manifest, so a changed option is seen and reruns
//! exactly the stages it affects.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::calibrate::CalibrateOptions;
use crate::classical::{ClassicalOptions, CompareOptions};
use crate::epipolar::EpipolarOptions;
use crate::features::FeatureOptions;
use crate::matching::MatchOptions;
use crate::motion::MotionOptions;
use crate::poses::PoseOptions;
use crate::projective::init::InitOptions;
use crate::projective::mapper::ProjectiveOptions;
use crate::tracks::TrackOptions;
use crate::upgrade::UpgradeOptions;

/// Where the data are. Paths are stored absolute in a work directory's config.toml.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Inputs {
    /// The folder of images.
    pub images: PathBuf,
    /// The pose file (or, for ViSP, the folder of pose files).
    pub poses: PathBuf,
}

/// Every option of the pipeline, with defaults.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub inputs: Inputs,
    pub poses: PoseOptions,
    pub motion: MotionOptions,
    pub features: FeatureOptions,
    #[serde(rename = "match")]
    pub matching: MatchOptions,
    pub tracks: TrackOptions,
    pub init: InitOptions,
    pub projective: ProjectiveOptions,
    pub upgrade: UpgradeOptions,
    /// The second metric start, from the image pairs' epipolar geometry and the robot's
    /// motions, where eq. 6 refuses.
    pub epipolar: EpipolarOptions,
    pub calibrate: CalibrateOptions,
    pub classical: ClassicalOptions,
    pub compare: CompareOptions,
}

#[derive(Debug, thiserror::Error)]
pub enum OptionsError {
    #[error("cannot read the config file {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid option: {0}")]
    Invalid(String),
    #[error("cannot store the options ({what}): {message}")]
    Store { what: &'static str, message: String },
}

impl OptionsError {
    /// The error of storing the options `what`, from a serialiser's error.
    pub fn store<E: std::fmt::Display>(what: &'static str) -> impl Fn(E) -> OptionsError {
        move |e| OptionsError::Store {
            what,
            message: e.to_string(),
        }
    }
}

impl Config {
    /// Reads a TOML config; absent keys take their defaults, unknown keys are an error.
    pub fn from_toml_file(path: &Path) -> Result<Config, OptionsError> {
        let text = std::fs::read_to_string(path).map_err(|source| OptionsError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        toml::from_str(&text).map_err(|e| OptionsError::Parse {
            path: path.to_path_buf(),
            message: e.message().to_string()
                + &e.span()
                    .map(|s| format!(" (at line {})", line_of(&text, s.start)))
                    .unwrap_or_default(),
        })
    }

    /// `base` with the keys a TOML file sets replaced (sections merged key by key): a file
    /// that sets `[calibrate] pose_prior_deg` changes that and keeps, say, the work directory's
    /// pose direction. The file is checked as [`Self::from_toml_file`] does (unknown keys,
    /// types, with the line).
    pub fn merged_with_file(base: &Config, path: &Path) -> Result<Config, OptionsError> {
        Config::from_toml_file(path)?;
        let text = std::fs::read_to_string(path).map_err(|source| OptionsError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let invalid = |message: String| OptionsError::Parse {
            path: path.to_path_buf(),
            message,
        };
        let file: toml::Table = toml::from_str(&text).map_err(|e| invalid(e.to_string()))?;
        let mut merged = toml::Table::try_from(base).map_err(|e| invalid(e.to_string()))?;
        fn merge(into: &mut toml::Table, from: toml::Table) {
            for (k, v) in from {
                match (into.get_mut(&k), v) {
                    (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge(a, b),
                    (_, v) => {
                        into.insert(k, v);
                    }
                }
            }
        }
        merge(&mut merged, file);
        toml::Value::Table(merged)
            .try_into()
            .map_err(|e: toml::de::Error| invalid(e.to_string()))
    }

    pub fn to_toml(&self) -> Result<String, OptionsError> {
        toml::to_string_pretty(self).map_err(OptionsError::store("config.toml"))
    }

    pub fn validate(&self) -> Result<(), OptionsError> {
        self.poses.validate().map_err(OptionsError::Invalid)?;
        self.motion.validate().map_err(OptionsError::Invalid)?;
        self.features.validate().map_err(OptionsError::Invalid)?;
        self.matching.validate().map_err(OptionsError::Invalid)?;
        self.tracks.validate().map_err(OptionsError::Invalid)?;
        self.upgrade.validate().map_err(OptionsError::Invalid)?;
        self.epipolar.validate().map_err(OptionsError::Invalid)?;
        self.classical.validate().map_err(OptionsError::Invalid)?;
        self.init.validate().map_err(OptionsError::Invalid)?;
        self.projective.validate().map_err(OptionsError::Invalid)?;
        self.calibrate.validate().map_err(OptionsError::Invalid)?;
        Ok(())
    }
}

fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].matches('\n').count() + 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_mapper_and_fit_options_name_their_key() {
        let mut c = Config::default();
        c.projective.initial_pairs = 0;
        assert_eq!(
            c.validate().unwrap_err().to_string(),
            OptionsError::Invalid("projective.initial_pairs must be at least 1".into()).to_string()
        );
        let mut c = Config::default();
        c.calibrate.max_hand_eye_mm = -1.0;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("calibrate.max_hand_eye_mm"));
    }

    #[test]
    fn every_section_is_validated_with_its_key() {
        let cases: Vec<(Box<dyn Fn(&mut Config)>, &str)> = vec![
            (
                Box::new(|c| c.tracks.refine.min_ncc = 2.0),
                "tracks.refine.min_ncc must lie in [-1, 1] (a correlation)",
            ),
            (
                Box::new(|c| c.tracks.min_length = 1),
                "tracks.min_length must be at least 2 (a point needs two views)",
            ),
            (
                Box::new(|c| c.upgrade.focal_guess_px = -5.0),
                "upgrade.focal_guess_px must be a number >= 0 (0: the larger image side)",
            ),
            (
                Box::new(|c| c.epipolar.focal_guesses.clear()),
                "epipolar.focal_guesses must be positive and not empty",
            ),
            (
                Box::new(|c| c.upgrade.max_iterations = 0),
                "upgrade.max_iterations must be at least 1",
            ),
            (
                Box::new(|c| c.projective.bundle.loss_scale = 0.0),
                "projective.bundle.loss_scale must be a positive number (px)",
            ),
            (
                Box::new(|c| c.projective.resection.max_trials = 0),
                "projective.resection.max_trials must be at least 1 and at least projective.resection.min_trials",
            ),
            (
                Box::new(|c| c.projective.intermediate_function_tolerance = 1.0),
                "projective.intermediate_function_tolerance must lie in [0, 1)",
            ),
            (
                Box::new(|c| c.matching.ransac.confidence = 1.0),
                "match.ransac.confidence must lie in (0, 1)",
            ),
            (
                Box::new(|c| c.init.ransac.confidence = 0.0),
                "init.ransac.confidence must lie in (0, 1)",
            ),
        ];
        assert!(Config::default().validate().is_ok());
        for (set, message) in cases {
            let mut c = Config::default();
            set(&mut c);
            assert_eq!(
                c.validate().unwrap_err().to_string(),
                format!("invalid option: {message}")
            );
        }
    }

    #[test]
    fn a_config_file_changes_only_the_keys_it_sets() {
        let mut base = Config::default();
        base.poses.direction = crate::poses::Direction::HandFromBase;
        base.inputs.images = "/data/images".into();
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("c.toml");
        std::fs::write(&p, "[calibrate]\npose_prior_deg = 0.2\n").unwrap();
        let c = Config::merged_with_file(&base, &p).unwrap();
        assert_eq!(c.calibrate.pose_prior_deg, Some(0.2));
        assert_eq!(c.poses.direction, crate::poses::Direction::HandFromBase);
        assert_eq!(c.inputs.images, base.inputs.images);
        assert_eq!(c.calibrate.pose_prior_mm, base.calibrate.pose_prior_mm);
        std::fs::write(&p, "[calibrate]\npose_prior = 0.2\n").unwrap();
        let e = Config::merged_with_file(&base, &p).unwrap_err().to_string();
        assert!(
            e.contains("unknown field `pose_prior`") && e.contains("line 2"),
            "{e}"
        );
    }

    #[test]
    fn toml_round_trip_and_unknown_keys() {
        let mut c = Config::default();
        c.motion.weak_axis_angle_deg = 12.5;
        let back: Config = toml::from_str(&c.to_toml().unwrap()).unwrap();
        assert_eq!(back, c);
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("c.toml");
        std::fs::write(&p, "[motion]\nweak_axis_angle = 3\n").unwrap();
        let e = Config::from_toml_file(&p).unwrap_err().to_string();
        assert!(e.contains("unknown field `weak_axis_angle`"), "{e}");
        assert!(e.contains("line 2"), "{e}");
    }
}
