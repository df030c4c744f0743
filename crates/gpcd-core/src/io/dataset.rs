//! Conventions of the score-denoise dataset layout (`<data>/pointclouds/test/<res>_poisson_<noise>/…`)
//! that more than one layer reads: the trainer writes validation sets in it, the quality
//! bench reads them and the PU-Net test set alike.

use std::path::Path;

/// The file `gpcd train val-set` leaves at the root of a validation layout.
pub const VALSET_MARKER: &str = "gpcd-valset.json";

/// Whether `data` is a validation layout of held-out training shapes (`gpcd train val-set`)
/// rather than the PU-Net test set: the paper's numbers do not apply to it.
pub fn is_validation_set(data: &Path) -> bool {
    data.join(VALSET_MARKER).is_file()
}
