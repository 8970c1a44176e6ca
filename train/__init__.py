"""The PyTorch trainer that streams synthgen shards: PPN, MARN and both end to end; further methods register
in train/registry.py.

Importing it needs no bpy. Package map (imports run one way, top to bottom; docs/architecture.md,
"Trainer"; tests/test_import_layers.py TRAIN_LAYERS):

    demo, __main__   `python -m train.demo` (the end-to-end job, `make demo`) and `python -m train` (the CLI)
    run          a training run: jobs (TrainJob, EvalJob), the loop and its start, the run folder, the
                 workflow (train_and_evaluate), the eval / show / predict commands
    registry     the methods by name (METHODS, get_method)
    e2e          PPN and MARN trained together
    evaluation   matching, per-instance records, metrics and reports, plots
    marn, ppn    the two networks, each behind the method interface
    method       the method interface (Method, MethodSpec, MethodContext, Prediction)
    data         streams and loaders, the decoded sample and the batch, transforms, classes, pose statistics
    backbones, geometry   the hand-written networks and weights; projection, rotations, symmetries
"""
