"""Is the die's rotation learnable from its pixels on this CPU? A probe, not the trainer.

The tiny PPN regresses rotation from the stride-32 cell that holds an object's centre; after
~3,000 steps its rotation was still at chance (BENCHMARKS.md). This probe asks the question
without the detector: a small CNN sees a 64 x 64 crop around each ground-truth instance
(centre and size from the true pose, jittered in training) and regresses the allocentric
rotation (6D, Gram-Schmidt; the rotation relative to the ray through the crop centre, which is
what a crop's appearance fixes), turned back into the camera frame for the errors. If it learns
here within minutes, the PPN's limit is where its rotation head looks, not the data.

    python -m bench.crop_rotation_probe --data /work/data/dice320 --minutes 10
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from train.data.streams import ShardStream
from train.geometry.conversions import rotation_6d_to_rotation_matrix
from train.geometry.symmetry import cube_rotations, face_toward_camera, geodesic_deg, rotation_error_modulo
from train.ppn.crop_rotation import (
    CropRotationHead,
    CropRotationNet,
    allocentric_to_egocentric,
    crop_instances,
    egocentric_to_allocentric,
)


def load_split(data: Path, split: str, limit: int | None) -> dict[str, torch.Tensor]:
    """All instances of a split: images (uint8, kept once), and per instance its image index, K, R, t."""
    images, Ks, idx, Rs, ts, vis = [], [], [], [], [], []
    for sample in ShardStream(data, split=split, shuffle_shards=False):
        n = int(sample.valid.sum())
        i = len(images)
        images.append((sample.image * 255).round().to(torch.uint8))
        for j in range(n):
            idx.append(i)
            Ks.append(sample.K)
            Rs.append(sample.R[j])
            ts.append(sample.t[j])
            vis.append(float(sample.visib_fract[j]))
        if limit and len(images) >= limit:
            break
    return {
        "images": torch.stack(images),
        "idx": torch.tensor(idx),
        "K": torch.stack(Ks),
        "R": torch.stack(Rs),
        "t": torch.stack(ts),
        "visib": torch.tensor(vis),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--crop", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--egocentric", action="store_true", help="regress the camera-frame rotation directly")
    ap.add_argument(
        "--group",
        action="store_true",
        help="symmetric regression modulo the cube's 24 rotations plus a 24-way classification of the pips",
    )
    ap.add_argument(
        "--bins",
        type=int,
        default=0,
        help="classify over this many rotation anchors (soft targets) instead of regressing",
    )
    ap.add_argument("--sigma-deg", type=float, default=15.0, help="width of the soft anchor targets")
    ap.add_argument("--jitter", type=float, default=0.1, help="training crop jitter (fraction of the side)")
    ap.add_argument("--out", type=Path, default=None, help="write the curve as JSON here")
    ap.add_argument(
        "--into-run",
        nargs=2,
        type=Path,
        metavar=("RUN", "NEW_RUN"),
        help="with --bins 4096: copy the --rotation-head crop run RUN to NEW_RUN with this probe's network as its "
        "crop head (its checkpoints' crop_rotation.net.*), for `python -m train eval --run NEW_RUN`",
    )
    args = ap.parse_args()
    if args.into_run and args.bins != 4096:
        ap.error("--into-run needs --bins 4096, the crop head's anchors")
    torch.manual_seed(0)
    info = json.loads((args.data / "models" / "models_info.json").read_text())
    diameter_m = float(next(iter(info.values()))["diameter"]) / 1000.0
    t0 = time.time()
    train = load_split(args.data, "train", None)
    val = load_split(args.data, "val", 200)
    keep = train["visib"] > 0.3
    print(
        f"loaded {len(train['images'])} train images ({int(keep.sum())} instances), "
        f"{len(val['images'])} val images ({len(val['idx'])} instances) in {time.time() - t0:.0f} s",
        flush=True,
    )
    train_ids = torch.nonzero(keep).squeeze(1)
    G = torch.from_numpy(cube_rotations()).float()
    net = CropRotationNet(outputs=args.bins if args.bins else 6 + (len(G) if args.group else 0))

    # the trainer's head, for its soft targets (an asymmetric class: the die's pips break the cube's symmetry)
    targets_of = CropRotationHead([np.eye(3)[None]], anchors=args.bins, sigma_deg=args.sigma_deg) if args.bins else None

    A = targets_of.anchors if args.bins else None

    def anchor_targets(R: torch.Tensor) -> torch.Tensor:
        return targets_of.targets(R, torch.zeros(len(R), dtype=torch.long))

    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    group = cube_rotations()

    def rotation(out: torch.Tensor) -> torch.Tensor:
        if args.bins:
            return A[out.argmax(1)]
        R = rotation_6d_to_rotation_matrix(out[:, :6])
        return R @ G[out[:, 6:].argmax(1)].transpose(-1, -2) if args.group else R

    curve = []
    step, start = 0, time.time()
    budget = args.minutes * 60
    while True:
        elapsed = time.time() - start
        last = elapsed > budget
        if step % 250 == 0 or last:
            net.eval()
            with torch.no_grad():
                crops, R_ray = crop_instances(val["images"], val["idx"], val["K"], val["t"], diameter_m, args.crop)
                R_pred = rotation(net(crops))
                if not args.egocentric:
                    R_pred = allocentric_to_egocentric(R_pred, R_ray)
            R_pred, R_gt = R_pred.double().numpy(), val["R"].double().numpy()
            err = geodesic_deg(R_pred, R_gt)
            mod = np.array([rotation_error_modulo(a, b, group) for a, b in zip(R_pred, R_gt, strict=True)])
            face = np.mean(
                [
                    face_toward_camera(a, t) == face_toward_camera(b, t)
                    for a, b, t in zip(R_pred, R_gt, val["t"].double().numpy(), strict=True)
                ]
            )
            row = {
                "step": step,
                "minutes": round(elapsed / 60, 2),
                "median_deg": float(np.median(err)),
                "within_45": float(np.mean(err <= 45) * 100),
                "median_mod24_deg": float(np.median(mod)),
                "face_pct": float(face * 100),
            }
            curve.append(row)
            print(json.dumps(row), flush=True)
            net.train()
        if last:
            break
        pick = train_ids[torch.randint(len(train_ids), (args.batch,))]
        t = train["t"][pick]
        crops, R_ray = crop_instances(
            train["images"], train["idx"][pick], train["K"][pick], t, diameter_m, args.crop, jitter=args.jitter
        )
        target = train["R"][pick] if args.egocentric else egocentric_to_allocentric(train["R"][pick], R_ray)
        out = net(crops)
        R_pred = rotation_6d_to_rotation_matrix(out[:, :6])
        if args.bins:
            loss = -(anchor_targets(target) * F.log_softmax(out, dim=1)).sum(dim=1).mean()
        elif args.group:
            d = ((R_pred[:, None] - target[:, None] @ G[None]) ** 2).sum(dim=(-1, -2)) / 8
            best = d.min(dim=1)
            loss = best.values.mean() + F.cross_entropy(out[:, 6:], best.indices)
        else:
            loss = ((R_pred - target) ** 2).sum(dim=(-1, -2)).mean() / 8
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
    if args.out:
        args.out.write_text(json.dumps(curve, indent=1))
    if args.into_run:
        into_run(net, *args.into_run)


def into_run(net: torch.nn.Module, run: Path, new_run: Path) -> None:
    """Copy a crop-head PPN run with `net` as its crop head's network, in every checkpoint."""
    import shutil

    if new_run.exists():
        raise SystemExit(f"{new_run} exists; give a new folder")
    shutil.copytree(run, new_run, ignore=shutil.ignore_patterns("eval", "predictions.png"))
    for path in sorted((new_run / "checkpoints").glob("*.pt")):
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        model = checkpoint["model"]
        head = {k: v for k, v in net.state_dict().items()}
        missing = [k for k in head if f"crop_rotation.net.{k}" not in model]
        if missing:
            raise SystemExit(
                f"{path}: no crop head with these keys ({missing[:3]}...); was it a --rotation-head crop run?"
            )
        for key, value in head.items():
            model[f"crop_rotation.net.{key}"] = value
        torch.save(checkpoint, path)
        print(f"{path}: crop head replaced by the probe's network")


if __name__ == "__main__":
    main()
