"""Train a run, then evaluate it and draw its predictions: what `python -m train ppn` does.

The loop (train.run.loop) trains and checkpoints; it does not evaluate. This module is the
caller that runs the final evaluation (train.run.evaluate_run.evaluate_run) and the prediction
sheet (train.run.visualize.draw_predictions) once a run has finished, so scripts (the demo,
benchmarks) and the CLI share one path.

Under torchrun (train.run.distributed) every rank trains; rank 0 alone then evaluates and draws,
while the other ranks return as soon as training ends (no barrier: an evaluation may outlast
any collective's timeout, and nothing after it needs them).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from train.run.jobs import EvalJob, TrainJob

__all__ = ["FINAL_REFINE_ITERATIONS", "train_and_evaluate"]

FINAL_REFINE_ITERATIONS = 2  # a finished MARN run is scored after 0, 1 and 2 iterations (the method's LINEMOD count)


def train_and_evaluate(
    job: TrainJob,
    *,
    progress: bool = True,
    stop_after_steps: int | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train (or resume) a run, then, when it finished and has validation data, its final evaluation.

    Args:
        job, progress, stop_after_steps, log: as train.run.loop.train_run (job: a train.run.jobs.TrainJob;
            its data: shards, or a train.data.streams.OnlineSource). The evaluation reads job.val with
            job.settings.on_error.

    Returns:
        train_run's {"step", "stopped"}; after a final evaluation also {"report", "baseline"}
        (train.run.evaluate_run.evaluate_run), written to RUN/eval/, with the sheet RUN/predictions.png
        (also an image in RUN/tensorboard/, train.run.tensorboard_log); a MARN run's "refine"
        (train.run.refine_eval.evaluate_refinement_run) instead.

    Raises:
        train.run.run_folder.RunError, ValueError, KeyboardInterrupt: as train.run.loop.train_run.
    """
    from train.run.distributed import session
    from train.run.evaluate_run import evaluate_run
    from train.run.loop import sigterm_as_interrupt, train_run
    from train.run.tensorboard_log import RunEvents
    from train.run.visualize import draw_predictions

    out = Path(job.out)
    with sigterm_as_interrupt(), session(job.device) as run:  # SIGTERM (also while evaluating) exits like Ctrl-C
        result = train_run(job, progress=progress, stop_after_steps=stop_after_steps, log=log)
        if result["stopped"] or job.val is None or not run.is_main:
            return result  # under torchrun rank 0 alone evaluates; the other ranks are done
        scoring = EvalJob(job.val, device=run.device(job.device), models=job.models, on_error=job.settings.on_error)
        if job.method == "marn":  # a refiner: scored on perturbed ground truth, iteration by iteration
            from train.run.refine_eval import evaluate_refinement_run

            result["refine"] = evaluate_refinement_run(
                out, FINAL_REFINE_ITERATIONS, scoring, progress=progress, log=log
            )
            return result
        result.update(evaluate_run(out, scoring, progress=progress, log=log))
        sheet = draw_predictions(out, scoring, out / "predictions.png")
        with RunEvents(out) as events:  # beside the loop's scalars in RUN/tensorboard/
            events.image("predictions", sheet, result["step"])
    log(f"predictions drawn in {sheet}")
    return result
