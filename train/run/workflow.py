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

__all__ = ["FINAL_REFINE_ITERATIONS", "train_and_evaluate"]

FINAL_REFINE_ITERATIONS = 2  # a finished MARN run is scored after 0, 1 and 2 iterations (the method's LINEMOD count)


def train_and_evaluate(
    data: Any,
    val: str | None,
    out: str | Path,
    settings: Any = None,
    device: str = "cpu",
    models: str | Path | None = None,
    progress: bool = True,
    stop_after_steps: int | None = None,
    log: Callable[[str], None] = print,
    method: str = "ppn",
) -> dict[str, Any]:
    """Train (or resume) a run, then, when it finished and has validation data, its final evaluation.

    Args:
        data, val, out, device, models, progress, stop_after_steps, log, method: as train.run.loop.train_run
            (data: shards, or a train.data.streams.OnlineSource).
        settings: a train.run.run_folder.TrainSettings (default: TrainSettings()).

    Returns:
        train_run's {"step", "stopped"}; after a final evaluation also {"report", "baseline"}
        (train.run.evaluate_run.evaluate_run), written to RUN/eval/, with the sheet RUN/predictions.png
        (also an image in RUN/tensorboard/, train.run.tensorboard_log).

    Raises:
        train.run.run_folder.RunError, ValueError, KeyboardInterrupt: as train.run.loop.train_run.
    """
    from train.run.distributed import session
    from train.run.evaluate_run import evaluate_run
    from train.run.loop import sigterm_as_interrupt, train_run
    from train.run.run_folder import TrainSettings
    from train.run.tensorboard_log import RunEvents
    from train.run.visualize import draw_predictions

    settings = TrainSettings() if settings is None else settings
    with sigterm_as_interrupt(), session(device) as run:  # SIGTERM (also while evaluating) exits like Ctrl-C
        result = train_run(data, val, out, settings, device, models, progress, stop_after_steps, log, method)
        if result["stopped"] or val is None or not run.is_main:
            return result  # under torchrun rank 0 alone evaluates; the other ranks are done
        device = run.device(device)
        if method == "marn":  # a refiner: scored on perturbed ground truth, iteration by iteration
            from train.run.refine_eval import evaluate_refinement_run

            result["refine"] = evaluate_refinement_run(
                out, val, FINAL_REFINE_ITERATIONS, device=device, progress=progress, log=log, models=models
            )
            return result
        result.update(evaluate_run(out, val, device=device, progress=progress, log=log, models=models))
        sheet = draw_predictions(out, val, Path(out) / "predictions.png", device=device, models=models)
        with RunEvents(out) as events:  # beside the loop's scalars in RUN/tensorboard/
            events.image("predictions", sheet, result["step"])
    log(f"predictions drawn in {sheet}")
    return result
