"""Stage 2's budget: what a crop of the two-stage PPN costs in the step, and how fast the crop network learns alone.

    .venv/bin/python -m bench.crop_net_probe --data TRAIN --val VAL [--minutes 6] [--learn 32x64,64x64]
        [--cost 32x128,32x256,64x64] [--out BENCHMARKS.md]

The two-stage PPN (`--size cpu`, train.ppn.two_stage_network) trains stage 1 on a batch of images and
stage 2 (CropNet) on crops drawn from recent images in the same step. Two questions decide how
many crops of which side that step should hold:

- **cost** (`--cost SIDExCROPS,...`): the whole bare training step (train.ppn.two_stage's
  loss, backward, Adam; batch 16 at 320 px, 2 threads, passive waiting, 8 timed steps after 6 of
  warm-up, on the first 6 batches of TRAIN) for each crop side and crop count. What stage 2 adds
  is the difference between rows.
- **learn** (`--learn SIDExCROPS,...`): CropNet alone, each variant in its own process on one
  thread (so two run side by side on two cores), for --minutes of wall clock: crops of TRAIN's
  instances at least 30% visible (the trainer's pool rule), cut at the true centre and apparent
  size moved by Gaussian noise of width U(0, 1) x 0.25 (the trainer's cap), with the trainer's
  three losses and weights (TwoStageConfig) and Adam at 1e-3. Every minute it scores VAL's
  instances on exact crops: class accuracy, the accuracy with each parent/child pair of classes
  merged (for the animal toys, whose parent and child differ in proportions only), and the median
  rotation error of the true class's output (allocentric, against the truth's). A variant ending
  in `/shared` classifies over one set of anchors for every class (TwoStageConfig's
  rotation_output "shared") instead of a set per class; one ending in `/6d` regresses rotation
  per class in 6D instead of classifying it over anchors. `+roll` after either turns each training
  crop by a uniform angle about its centre (TwoStageConfig's crop_roll_deg 180), its rotation and
  residual targets turned with it (train.ppn.crop_spec.CropSpec).

The images are those the trainer sees (train.data.streams.make_loader at 320 px; TRAIN augmented as in
training, once). Without a GPU nothing else should run beside it: the rows are wall-clock rates.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.report import machine_description, update_section

REPO = Path(__file__).resolve().parents[1]
HEADING = "## Stage 2's budget: crop side and crops per step (bench/crop_net_probe.py)"
INPUT_SIZE = 320
JITTER = 0.25  # train.ppn.two_stage.JITTER_RANGE's cap


def _variants(text: str, rotations: bool = False) -> list[tuple]:
    """Parse "32x64,64x64/6d" into [(32, 64), (64, 64)] (crop side, crops), with the rotation
    output ("anchors", or "shared" or "6d" after a slash, each maybe with "+roll") as a third item
    when `rotations`."""
    out = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        shape, _, rotation = item.partition("/")
        side, _, count = shape.partition("x")
        output, _, roll = rotation.partition("+")
        known = output in ("", "anchors", "shared", "6d") and roll in ("", "roll")
        if not (side.isdigit() and count.isdigit() and known):
            raise SystemExit(
                f"crop_net_probe: {item!r} is not SIDExCROPS[/anchors|/shared|/6d][+roll] (e.g. 32x256, "
                "32x64/shared or 32x64/shared+roll)"
            )
        rotation = (output or "anchors") + ("+roll" if roll else "")
        out.append((int(side), int(count), rotation) if rotations else (int(side), int(count)))
    return out


def load_instances(data: str, split: str, limit: int, augment: bool) -> dict:
    """The first `limit` images of a split at the network input, and their crop-eligible instances."""
    import torch

    from train.data.objects import load_object_set
    from train.data.streams import make_loader
    from train.ppn.objectness import objectness_targets

    objects = load_object_set(Path(data) / "models")
    table = torch.from_numpy(objects.lookup_table())
    diameters = torch.tensor([c.diameter for c in objects.classes])
    loader = make_loader(data, 16, 1, input_size=INPUT_SIZE, split=split, augment=augment)
    keys = ("K", "classes", "uv", "size", "index", "R")
    out: dict = {k: [] for k in (*keys, "images")}
    seen = 0
    for batch in loader:
        valid = batch.valid
        classes = table[torch.where(valid, batch.obj_ids, 0)]
        grid = objectness_targets(
            batch.K, batch.t, diameters[classes], valid, batch.visib_fract, INPUT_SIZE, INPUT_SIZE // 32
        )
        visible = torch.isnan(batch.visib_fract) | (batch.visib_fract >= 0.3)
        b, m = ((grid.centre_cell >= 0) & visible).nonzero(as_tuple=True)
        out["images"].append((batch.image * 255).round().to(torch.uint8))
        values = (batch.K[b], classes[b, m], grid.uv[b, m], grid.size[b, m], b + seen, batch.R[b, m])
        for key, value in zip(keys, values, strict=True):
            out[key].append(value)
        seen += len(batch.image)
        if seen >= limit:
            break
    result = {k: torch.cat(v) for k, v in out.items()}
    result["names"] = objects.names
    return result


def learn(args: argparse.Namespace, side: int, crops: int, rotation: str) -> list[dict]:
    """CropNet alone for args.minutes on one thread (module docstring): the validation curve.

    rotation "anchors" is CropNet's per-class anchor classification; "6d" replaces it by a per-class
    6D regression (Zhou et al. 2019; a head of CropNet's width, Gram-Schmidt, loss ||R - R*||^2 / 8
    times the same weight) on the same features.
    """
    import torch
    import torch.nn.functional as F
    from torch import nn

    from train.data.objects import load_object_set, rotations_with_identity
    from train.geometry.conversions import rotation_6d_to_rotation_matrix
    from train.geometry.symmetry import geodesic_deg
    from train.ppn.crop_spec import CropSpec
    from train.ppn.two_stage_network import CropNet, TwoStageConfig

    rotation, _, roll = rotation.partition("+")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    train = load_instances(args.data, "train", args.train_images, augment=True)
    val = load_instances(args.val, args.val_split, args.val_images, augment=False)
    objects = load_object_set(Path(args.data) / "models")
    names = objects.names
    config = TwoStageConfig(num_classes=len(names))
    net = CropNet([rotations_with_identity(c.symmetries) for c in objects.classes], side, config.crop_width,
                  config.anchor_count, shared=rotation == "shared")  # fmt: skip
    features = 16 * config.crop_width
    six_d = nn.Sequential(nn.Linear(features, features), nn.ReLU(), nn.Linear(features, 6 * len(names)))
    with torch.no_grad():  # each class's output starts at the identity
        six_d[-1].weight.mul_(1e-3)
        six_d[-1].bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0]).repeat(len(names)))
    params = [*net.parameters(), *(six_d.parameters() if rotation == "6d" else ())]
    optimiser = torch.optim.Adam(params, 1e-3)

    def forward(x: torch.Tensor, classes: torch.Tensor) -> tuple[dict, torch.Tensor]:
        """CropNet's class and residual outputs, and the true classes' rotation output: (n, 3, 3)
        allocentric rotations (6d) or (n, anchors) logits. One pass through the features."""
        features_ = net.net.features(x)
        out = {"class_logits": net.class_head(features_), "residual": net.residual_head(features_)}
        rows = torch.arange(len(x))
        if rotation == "6d":
            return out, rotation_6d_to_rotation_matrix(six_d(features_).view(len(x), len(names), 6)[rows, classes])
        return out, net.per_class_logits(net.net.head(features_))[rows, classes]

    # parent/child pairs merged: a class's "species" is its name without the suffix
    species = [n.rsplit("_", 1)[0] if n.endswith(("_parent", "_child")) else n for n in names]
    species_of = torch.tensor([sorted(set(species)).index(s) for s in species])

    def cut(data: dict, index: torch.Tensor, uv: torch.Tensor, size: torch.Tensor, turn: bool = False) -> tuple:
        angle = (2 * torch.rand(len(index)) - 1) * math.pi if turn else None
        spec = CropSpec(data["index"][index], data["K"][index], uv, size, angle)
        crops_, _ = spec.cut(data["images"], side)
        return spec, crops_, spec.allocentric(data["R"][index])

    everything = torch.arange(len(val["classes"]))
    _, val_crops, val_R = cut(val, everything, val["uv"], val["size"])
    curve, step, start, next_eval = [], 0, time.perf_counter(), 0.0
    while True:
        elapsed = time.perf_counter() - start
        if elapsed >= next_eval or elapsed >= args.minutes * 60:
            net.eval()
            with torch.no_grad():
                truth = val["classes"]
                out, rot = forward(val_crops, truth)
                predicted = out["class_logits"].argmax(1)
                R = rot if rotation == "6d" else net.decode(rot)
                error = geodesic_deg(R.double().numpy(), val_R.double().numpy())
            net.train()
            curve.append({
                "minutes": round(elapsed / 60, 2), "steps": step,
                "class_pct": 100 * (predicted == truth).float().mean().item(),
                "species_pct": 100 * (species_of[predicted] == species_of[truth]).float().mean().item(),
                "rot_median_deg": float(np.median(error)),
            })  # fmt: skip
            print(f"{side}x{crops}/{rotation}{'+' + roll if roll else ''}: {json.dumps(curve[-1])}", file=sys.stderr,
                  flush=True)  # fmt: skip
            next_eval += 60
            if elapsed >= args.minutes * 60:
                return curve
        pick = torch.randint(0, len(train["classes"]), (crops,))
        noise = torch.randn(crops, 3) * (JITTER * torch.rand(crops, 1))
        size = train["size"][pick]
        spec, x, R_allo = cut(train, pick, train["uv"][pick] + size[:, None] * noise[:, :2], size * noise[:, 2].exp(),
                              turn=roll == "roll")  # fmt: skip
        classes = train["classes"][pick]
        out, rot = forward(x, classes)
        if rotation == "6d":
            rot_loss = (rot - R_allo).square().sum((1, 2)).mean() / 8
        else:
            rot_loss = net.loss_from_logits(rot, classes, R_allo)
        residual = (out["residual"] - spec.residual_targets(train["uv"][pick], size)).abs().sum(1).mean()
        loss = (
            config.class_weight * F.cross_entropy(out["class_logits"], classes)
            + config.rot_weight * rot_loss
            + config.residual_weight * residual
        )
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        step += 1


def cost(data: str, variants: list[tuple[int, int]]) -> dict[str, float]:
    """Median seconds of the whole two-stage training step per (side, crops) (module docstring)."""
    import torch

    from train.__main__ import size_schedule
    from train.data.objects import load_object_set
    from train.data.pose_stats import PoseStatistics
    from train.data.streams import make_loader
    from train.method import MethodContext, StepInfo
    from train.registry import get_method
    from train.run.jobs import TrainJob
    from train.run.loop import method_loader_kwargs, train_run
    from train.run.run_folder import TrainSettings, read_run_json
    from train.run.threads import apply_threads

    apply_threads(2)
    settings = TrainSettings(config="cpu", batch_size=16, num_workers=1, epochs=1000, val_every=0,
                             checkpoint_every=10**6, log_every=10**6, **size_schedule("cpu"))  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        train_run(TrainJob(data, run, settings=settings), progress=False, stop_after_steps=1, log=lambda s: None)
        meta = read_run_json(run)
    objects = load_object_set(meta["models"], meta["obj_ids"], settings.eval_points, settings.seed)
    context = MethodContext(settings, objects, PoseStatistics.from_json(meta["pose_statistics"]), torch.device("cpu"))
    spec = get_method("ppn")
    kwargs = method_loader_kwargs(spec.build(meta["method_config"], context), settings, True, int(meta["max_objects"]))
    loader = make_loader(data, split="train", **{**kwargs, "num_workers": 0})
    loader.dataset.set_epoch(0)
    batches = [b for _, b in zip(range(6), loader, strict=False)]
    result = {}
    for side, crops in variants:
        net = spec.build({**meta["method_config"], "crop_size": side, "crops_per_step": crops}, context)
        optimiser = torch.optim.Adam(net.model.parameters(), 1e-3)
        targets = [net.targets(b) for b in batches]
        net.model.train()
        times = []
        for i in range(14):  # 6 warm-up steps fill the crop pool
            t0 = time.perf_counter()
            terms = net.loss_terms(batches[i % 6], targets[i % 6], StepInfo(i, 1000, False))
            optimiser.zero_grad(set_to_none=True)
            terms["total"].backward()
            optimiser.step()
            if i >= 6:
                times.append(time.perf_counter() - t0)
        result[f"{side}x{crops}"] = statistics.median(times)
        print(f"cost {side}x{crops}: {result[f'{side}x{crops}']:.3f} s", file=sys.stderr, flush=True)
    return result


def section(args: argparse.Namespace, costs: dict[str, float], curves: dict[str, list[dict]]) -> str:
    import torch

    lines = [
        HEADING,
        "",
        f"Machine: {machine_description()}, no GPU; torch {torch.__version__}; {time.strftime('%Y-%m-%d')}. "
        f"Data: TRAIN `{args.data}` (first {args.train_images} images), VAL `{args.val}` (first {args.val_images} "
        f"images of its {args.val_split} split). Command: `python -m bench.crop_net_probe --data TRAIN --val VAL "
        f"--minutes {args.minutes:g} --learn {args.learn} --cost {args.cost}`.",
        "",
    ]
    if costs:
        lines += ["The whole training step (batch 16, 2 threads), by stage 2's crop side x crops per step:", "",
                  "| crops | s/step (median of 8) |", "| --- | ---: |"]  # fmt: skip
        lines += [f"| {k} | {v:.3f} |" for k, v in costs.items()]
        lines.append("")
    if curves:
        lines += [f"CropNet alone, one thread each, two side by side, {args.minutes:g} min; VAL on exact crops:", "",
                  "| crops | minutes | steps | class acc % | parent/child merged % | median rot (deg) |",
                  "| --- | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
        for name, curve in curves.items():
            for row in curve[1::2] + ([curve[-1]] if len(curve) % 2 == 1 else []):
                lines.append(f"| {name} | {row['minutes']:.1f} | {row['steps']} | {row['class_pct']:.1f} | "
                             f"{row['species_pct']:.1f} | {row['rot_median_deg']:.1f} |")  # fmt: skip
        lines.append("")
    if args.notes:
        lines += [Path(args.notes).read_text().strip(), ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a rendered dataset with a train split")
    ap.add_argument("--val", required=True, help="a dataset rendered with another seed")
    ap.add_argument("--val-split", default="train", help="VAL's split to score (default train: all of it)")
    ap.add_argument("--train-images", type=int, default=2500)
    ap.add_argument("--val-images", type=int, default=300)
    ap.add_argument("--minutes", type=float, default=6.0)
    ap.add_argument("--learn", default="32x64,64x64,32x64/6d",
                    help="SIDExCROPS[/anchors|/shared|/6d][+roll],... for CropNet alone ('' for none; /shared: "
                         "one set of anchors for every class; /6d: 6D regression; +roll: turned crops)")  # fmt: skip
    ap.add_argument("--cost", default="32x128,32x256,64x64", help="SIDExCROPS,... for the step ('' for none)")
    ap.add_argument("--notes", default=None, help="a markdown file added below the tables")
    ap.add_argument("--out", default=None, help="write the section into this markdown file (BENCHMARKS.md)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)  # one learn variant, JSON to stdout
    args = ap.parse_args()
    if args.child:
        print(json.dumps(learn(args, *_variants(args.child, rotations=True)[0])))
        return
    costs = cost(args.data, _variants(args.cost)) if args.cost else {}
    curves: dict[str, list[dict]] = {}
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "PYTHONPATH": str(REPO)}
    passed = ["--data", args.data, "--val", args.val, "--val-split", args.val_split, "--minutes", str(args.minutes),
              "--train-images", str(args.train_images), "--val-images", str(args.val_images)]  # fmt: skip
    pending = [f"{s}x{c}/{r}" for s, c, r in _variants(args.learn, rotations=True)]
    while pending:  # as many side by side as there are cores, one thread each
        now, pending = pending[: os.cpu_count() or 1], pending[os.cpu_count() or 1 :]
        command = [sys.executable, "-m", "bench.crop_net_probe", *passed, "--child"]
        children = {n: subprocess.Popen([*command, n], stdout=subprocess.PIPE, env=env) for n in now}
        for name, child in children.items():
            stdout, _ = child.communicate()
            if child.returncode:
                raise SystemExit(f"crop_net_probe: the {name} variant failed (exit {child.returncode})")
            curves[name] = json.loads(stdout)
    text = section(args, costs, curves)
    print(text)
    if args.out:
        update_section(args.out, HEADING, text)


if __name__ == "__main__":
    main()
