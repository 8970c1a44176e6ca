"""The PyTorch trainer that streams synthgen shards: PPN today; further methods register in train/registry.py.

Importing it needs no bpy. Module map (imports run one way, top to bottom; docs/architecture.md,
"Trainer"):

    demo         `python -m train.demo`: the end-to-end job on built-in defaults (`make demo`)
    __main__     `python -m train`: the CLI
    workflow     train_and_evaluate: a run trained, then evaluated and drawn (what `ppn` does)
    loop         the generic training loop (schedule, time budget, checkpoints, exact resume, log)
    visualize    the prediction contact sheet (RUN/predictions.png)
    evaluate     matching, per-instance records, the mean-pose baseline, evaluate_run (RUN/eval/)
    run_folder   settings, run.json, checkpoints, models-folder resolution, load_run
    methods      the method interface (base), the registry (METHODS, get_method), PPN (ppn)
    models, targets, losses, decode   PPN's network, grid targets, loss and decoding / NMS
    data, transforms, objects, pose_stats, metrics, geometry, plot   shared building blocks
"""
