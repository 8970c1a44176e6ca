"""Benchmarks: each measures one thing and writes its section of BENCHMARKS.md (or prints it).

Run one from the repository root as a module, e.g. `.venv/bin/python -m bench.render --images 4`;
`--help` gives its options. This package lives in the repository only (it is not installed with
synthgen).

Rendering and generation:
    render           seconds per image per backend and preset, against a naive Blender script
    mitsuba_floor    the Mitsuba backend against a bare kept-scene Mitsuba script
    generate         `synthgen render` images/s with 1 and 2 workers, cost per stage
    overscan         what rendering the augmented image's preimage costs
    exposure         object brightness and clipped share, exposure model off and on
    soak             memory over thousands of renders with one persistent renderer
    online           whether rendering while training keeps up with the training step

Training:
    trainer_speed        PPN forward and step per image, loader against the step, ADD-S against brute force
    train_step           the real training loop against a bare step of the same network
    learning_run         record a finished PPN run against the baseline and the method's figures
    rotation_experiments the tiny PPN once per candidate change to its rotation
    crop_rotation_probe  whether the die's rotation is learnable from a crop alone
    crop_net_probe       stage 2's crop side and crops per step: cost in the step, learning alone
    marn_ablation        MARN's four variants on the same data and budget
    crop_render          crop render time per pose (train.marn.crop_render)
    refine               the refinement's costs: crop renders, MARN steps, waiting for renders, fps

Shared code: report (writing sections into BENCHMARKS.md), variants (one training run of a sweep
in its own process), naive_blender (the render benchmark's baseline). bench/full_run.sh is the
full-size PPN run on a GPU.
"""
