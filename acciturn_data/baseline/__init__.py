"""Reference baseline (needs torch + torchvision): stage-1 relative-pose network, per-clip
calibration of a release, stage-2 absolute-pose network (PoseContrast head), trainer and
predictor. Nothing here is imported by the rest of acciturn_data."""
