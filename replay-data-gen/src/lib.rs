//! Blensor-style LiDAR and depth-camera simulator with ground truth (being written).
