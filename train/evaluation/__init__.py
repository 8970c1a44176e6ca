"""Scoring pose predictions with the field's metrics: matching, per-instance records, reports, pictures.

    matching    detections to ground-truth instances (the evaluation's rule)
    evaluate    evaluate_model: a method over a loader -> per-instance records; BOP results CSV
    metrics     ADD, ADD-S, ADD(-S), their AUC, 2D-Proj, detection and class accuracy; the report
    confusion   the classification confusion matrix
    plot        the learning curve and the confusion matrix as PNG

Evaluation never imports the training run (train.run); train.run.evaluate_run scores a run folder with it.
"""
