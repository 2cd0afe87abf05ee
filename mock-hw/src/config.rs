//! [`MockConfig`]: how a daemon configuration or command line asks for a
//! simulated rig (scene file or built-in scene, faults, time scale).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::fault::Fault;
use crate::rig::MockRig;
use crate::scene::{BUILTIN_SIZE, MockScene, SceneError};

/// A simulated rig as a configuration asks for it:
///
/// ```toml
/// scene = "mock-hw/scenes/two-layer.toml"  # optional: the built-in scene
/// faults = ["drop@20", "slow@3"]            # optional
/// time_scale = 0.1                          # optional: overrides [timing]
/// ```
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MockConfig {
    /// Scene TOML file; `None` is [`MockScene::builtin`] at [`BUILTIN_SIZE`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<PathBuf>,
    /// Faults to inject.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub faults: Vec<Fault>,
    /// Overrides the scene's `timing.time_scale`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_scale: Option<f64>,
}

impl MockConfig {
    /// The scene this configuration names, with its time scale applied.
    pub fn scene(&self) -> Result<MockScene, SceneError> {
        let mut scene = match &self.scene {
            Some(path) => MockScene::from_toml_file(path)?,
            None => MockScene::builtin(BUILTIN_SIZE, BUILTIN_SIZE),
        };
        if let Some(t) = self.time_scale {
            scene.timing.time_scale = t;
        }
        Ok(scene)
    }

    /// Builds the rig.
    pub fn build(&self) -> Result<MockRig, SceneError> {
        MockRig::new(self.scene()?, self.faults.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_builds() {
        let c: MockConfig = toml::from_str(
            "scene = \"scenes/two-layer.toml\"\nfaults = [\"drop@2\"]\ntime_scale = 0.0\n",
        )
        .unwrap();
        let c = MockConfig {
            scene: Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(c.scene.unwrap())),
            ..c
        };
        let scene = c.scene().unwrap();
        assert_eq!(scene.timing.time_scale, 0.0);
        assert_eq!(scene.size(), (BUILTIN_SIZE, BUILTIN_SIZE));
        let rig = c.build().unwrap();
        assert_eq!(rig.faults(), c.faults);
        let d = MockConfig::default().scene().unwrap();
        assert_eq!(d.timing.time_scale, 1.0);
        assert!(toml::from_str::<MockConfig>("scnee = \"x\"").is_err());
        assert!(toml::from_str::<MockConfig>("faults = [\"melt@1\"]").is_err());
        let missing = MockConfig {
            scene: Some("/nonexistent.toml".into()),
            ..MockConfig::default()
        };
        assert_eq!(missing.build().unwrap_err().code(), "scene_unreadable");
    }
}
