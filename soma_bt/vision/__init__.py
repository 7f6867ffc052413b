"""Vision: from an RGB-D `Frame` to a `Scene` (pieces, poses, contacts, clusters, push arrows).

Entry point: `soma_bt.vision.scene.perceive(frame, cfg, hsv=None) -> Scene`. Modules:
`segmentation` (HSV masks, calibration, HSV files), `raster` (metric top-down footprints),
`contacts` (thick contours, overlaps, clusters), `arrows` (PCA push arrows), `poses` (3-D pose
and rest orientation), `scene` (Scene, perceive), `overlay` (debug images), `evaluate`
(comparison with simulator truth; evaluation only), `cli` (the `vision` command).
"""
