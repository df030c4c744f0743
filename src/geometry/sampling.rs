//! Surface sampling of meshes (area-weighted random, Poisson disk). (Being written.)
