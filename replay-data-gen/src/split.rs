//! The held-out split: scenes and seeds that training never sees.
//!
//! Evaluation (benches, the CI quality test, BENCHMARKS.md) uses held-out seeds and scenes;
//! trainers refuse them ([`check_training`]). Procedural scenes (`street`) are a different
//! street for every seed, so a seed is a scene.

use crate::error::{Error, Result};

/// Seeds below this are held out (evaluation only).
pub const FIRST_TRAINING_SEED: u64 = 1000;

/// Built-in scenes used only for evaluation.
pub const HELD_OUT_SCENES: &[&str] = &["street-small", "bunny-turntable"];

/// Whether `(scene, seed)` belongs to the held-out split.
pub fn is_held_out(scene: &str, seed: u64) -> bool {
    seed < FIRST_TRAINING_SEED || HELD_OUT_SCENES.contains(&scene)
}

/// Fails when a trainer is asked for held-out data.
pub fn check_training(scene: &str, seed: u64) -> Result<()> {
    if is_held_out(scene, seed) {
        return Err(Error::config(
            "training data",
            format!(
                "scene {scene:?} seed {seed} is in the held-out split (seeds < {FIRST_TRAINING_SEED} and scenes {HELD_OUT_SCENES:?} are for evaluation only)"
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn held_out_split_is_refused_for_training() {
        assert!(check_training("street", 1000).is_ok());
        assert!(check_training("street", 7).is_err());
        assert!(check_training("street-small", 5000).is_err());
    }
}
