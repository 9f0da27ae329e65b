"""Reference baseline (needs torch + torchvision): stage-1 relative-pose network, stage-2
absolute-pose network (PoseContrast head), trainer, predictor and the ``train`` / ``predict``
commands. Writing a calibrated release is a build step (:mod:`builders.calibrate`). Nothing
here is imported by the rest of acciturn_data except the torch-free ``calibrate`` (the
calibration-error histogram of ``acciturn info``) and ``commands`` (the CLI table).

Modules: ``config`` (training settings, torch-free), ``stages`` (what differs between stage 1
and stage 2), ``checkpoints`` (the run folder, resuming, reading a checkpoint), ``train`` (the
loop; re-exports the public names of the three), ``inference`` and ``predict`` (a checkpoint
applied to images, a release or a folder), ``models``, ``losses``, ``bins``, ``data``."""
