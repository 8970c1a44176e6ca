"""A training run: the loop, its folder and checkpoints, and the commands that score and draw a run.

jobs            TrainJob and EvalJob: what a command asks of a run
loop            the generic training loop (schedule, time budget, checkpoints, exact resume, log)
run_start       what a session starts from: a new run's data scan, or a resumed run's checks
run_folder      settings, run.json, checkpoints, models-folder resolution, load_run
workflow        train_and_evaluate: a run trained, then evaluated and drawn (what `ppn` does)
evaluate_run    `python -m train eval`: a run's model and the mean-pose baseline -> RUN/eval
refine_eval     `python -m train eval --refine K`: a MARN run scored after each iteration
predict         `python -m train predict`: a trained run on a user's own images
visualize       the prediction contact sheet (RUN/predictions.png)
distributed     torchrun detection, the process group, DDP and rank helpers
tensorboard_log RUN/tensorboard events beside RUN/log.csv
threads         CPU threads and OpenMP's passive waiting
"""
