"""What a command asks of a run: `TrainJob` (train one) and `EvalJob` (score or draw one on a dataset).

The same groups of inputs go to the loop and the workflow (train.run.loop.train_run,
train.run.workflow.train_and_evaluate) and to the scoring commands (train.run.evaluate_run,
train.run.refine_eval, train.run.visualize); each group is one frozen value here, built once by the
CLI (train.__main__) or a script.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from train.data.streams import OnlineSource
from train.run.run_folder import TrainSettings

__all__ = ["EvalJob", "TrainJob"]


@dataclass(frozen=True)
class TrainJob:
    """A training run to train (or resume): what `python -m train ppn|marn|e2e` is given.

    Attributes:
        data: training shards: a dataset folder (its "train" split when it has one) or URLs; or a
            train.data.streams.OnlineSource: samples rendered while training
            (train.data.streams.OnlineStream), no shards read; pose statistics from the scene's specs,
            the models folder written to RUN/models (or the cache's DIR/models), run.json "online"
            records the settings.
        out: the run folder; an existing run with the same method and settings resumes.
        val: validation shards: a dataset folder (its "val" split when it has one) or URLs; None: no
            validation.
        settings: the run's TrainSettings (with its method options and on_error).
        method: a train.registry name ("ppn", "marn", "e2e").
        device: "cpu" or "cuda[:i]" (under torchrun "cuda" becomes cuda:LOCAL_RANK).
        models: BOP models folder (default: DATA/models for a dataset folder; on resume, the
            run's recorded one; train.run.run_folder.models_folder).
    """

    data: str | OnlineSource
    out: str | Path
    val: str | None = None
    settings: TrainSettings = field(default_factory=TrainSettings)
    method: str = "ppn"
    device: str = "cpu"
    models: str | Path | None = None


@dataclass(frozen=True)
class EvalJob:
    """A dataset to score a trained run on (or draw its predictions on): what `python -m train eval|show` is given.

    Attributes:
        data: a dataset folder or shard URLs.
        split: the dataset split (default: "val" when the folder has one, else all shards).
        device: where the networks run ("cpu", "cuda[:i]").
        checkpoint: the run's checkpoint, "best" (falls back to "last" when the run never
            validated) or "last".
        models: the BOP models folder (default: DATA/models for a dataset folder, else the one
            recorded in the run's run.json; train.run.run_folder.models_folder).
        max_images: score the first N images only (None: all).
        out_dir: where the tables go (default: the command's folder in the run, RUN/eval).
        json_path: also write the report JSON here (and CSV beside it).
        bop_results: also write the poses as a BOP challenge results CSV here.
        on_error: a bad sample or shard in `data`: "raise" or "skip" (train.data.streams.ShardStream).
    """

    data: str
    split: str | None = None
    device: str = "cpu"
    checkpoint: str = "best"
    models: str | Path | None = None
    max_images: int | None = None
    out_dir: str | Path | None = None
    json_path: str | Path | None = None
    bop_results: str | Path | None = None
    on_error: str = "raise"
