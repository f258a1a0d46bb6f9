"""Train the RoNIN-style velocity network on an exported window data set.

    python training/train.py --data DIR --out OUT [--frame hacf|heading] [--width 1.0]
        [--batch-size 32] [--lr 1e-4] [--epochs 500] [--patience 30] [--seed 0]
        [--device auto|cpu|cuda] [--threads N] [--max-minutes M] [--resume]
        [--norm batch|group] [--equivariance-weight L]
        [--val-runs RUNS... [--select-by val-loss|trajectory] [--piggyback BIN]]

Writes into OUT:
    last.pt        full training state after the latest finished epoch (for --resume)
    best.pt        the weights with the lowest validation loss so far
    best-trajectory.pt  with --val-runs: the weights with the lowest RTE@1 m on those runs
    log.json       configuration, per-epoch train/val loss, best epoch, why it stopped
    model.onnx     best.pt (or best-trajectory.pt, --select-by trajectory) exported (opset 17,
                   dynamic batch), checked against onnxruntime
    MODEL_CARD.md  data, architecture, scores and the command that reproduces the run

Validation is split by run, from each run's `split` field in the manifest. Training stops when
the validation loss has not improved for --patience epochs, after --epochs epochs, or when the
--max-minutes budget would be exceeded (an unfinished epoch is thrown away, so a later
--resume repeats it and the result stays the same as one uninterrupted run).

RIO (Cao et al. 2022): `--equivariance-weight L` adds its rotation-equivariance loss,
L · MSE(f(R x), R f(x)) for a random rotation R about z of each window, beside the MSE;
`--norm group` its GroupNorm. With `--val-runs` every candidate (each `--score-every` epochs)
is also scored by the integrated trajectory — RTE@1 m of `piggyback eval` on those runs
(`trajectory_score.py`) — and `--select-by trajectory` exports the best of those instead.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from common import (CHECKPOINT_KIND, TrainingError, atomic_torch_save,  # noqa: E402
                    atomic_write_json, file_sha256, load_checkpoint, select_device, set_threads)
from dataset import FRAMES, MANIFEST, DatasetError, load_manifest, load_split  # noqa: E402
from model import NORMS, ResNet1D, parameter_count  # noqa: E402
from trajectory_score import ScoreError, score  # noqa: E402

# Settings that define the run: --resume refuses to continue when any of them changed.
IDENTITY_KEYS = ("frame", "width", "dropout", "batch_size", "lr", "seed", "augment",
                 "steps_per_epoch", "manifest_sha256", "norm", "equivariance_weight",
                 "val_runs")
# What a run made before a key existed had.
IDENTITY_DEFAULTS = {"norm": "batch", "equivariance_weight": 0.0, "val_runs": []}


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="Train the velocity network (RoNIN ResNet1D).")
    ap.add_argument("--data", required=True, help="data set folder (holds manifest.json)")
    ap.add_argument("--out", required=True, help="output folder for checkpoints, log, ONNX, card")
    ap.add_argument("--frame", choices=FRAMES, default="hacf",
                    help="hacf: the paper's frame (what the RAE stage needs); heading: inputs and "
                         "targets rotated by -yaw (no rotation augmentation)")
    ap.add_argument("--width", type=float, default=1.0, help="channel width multiplier")
    ap.add_argument("--dropout", type=float, default=0.5)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--epochs", type=int, default=500, help="maximum number of epochs")
    ap.add_argument("--patience", type=int, default=30,
                    help="stop after this many epochs without a better validation loss")
    ap.add_argument("--steps-per-epoch", type=int, default=0,
                    help="cap on optimiser steps per epoch (0: one full pass over the training set)")
    ap.add_argument("--no-augment", dest="augment", action="store_false",
                    help="turn off the random horizontal rotation (hacf frame only)")
    ap.add_argument("--norm", choices=NORMS, default="batch",
                    help="batch: BatchNorm (RoNIN); group: GroupNorm (RIO)")
    ap.add_argument("--equivariance-weight", type=float, default=0.0,
                    help="RIO's rotation-equivariance loss weight (0: off; hacf frame only)")
    ap.add_argument("--val-runs", nargs="+", default=[], metavar="RUN",
                    help="recordings with truth (the validation split's) on which every "
                         "candidate's integrated trajectory is scored (RTE@1 m, piggyback eval)")
    ap.add_argument("--select-by", choices=("val-loss", "trajectory"), default="val-loss",
                    help="which best epoch is exported: the lowest validation loss, or the "
                         "lowest RTE@1 m on --val-runs")
    ap.add_argument("--score-every", type=int, default=1,
                    help="score the trajectory every N epochs (and the last epoch when the run "
                         "ends by --epochs or early stopping)")
    ap.add_argument("--piggyback", default="target/release/piggyback",
                    help="the binary that scores trajectories")
    ap.add_argument("--eval-config", default=None,
                    help="the daemon config the trajectory score runs with (default: built-in)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="wall-clock budget for this invocation")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    ap.add_argument("--no-export", dest="export", action="store_false",
                    help="skip ONNX export, ONNX check and model card at the end")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    if a.batch_size < 2 and a.norm == "batch":
        ap.error("--batch-size must be at least 2 (batch norm)")
    if a.lr < 0:
        ap.error("--lr must be >= 0")
    if a.epochs < 1 or a.patience < 1:
        ap.error("--epochs and --patience must be >= 1")
    if a.equivariance_weight < 0:
        ap.error("--equivariance-weight must be >= 0")
    if a.equivariance_weight > 0 and a.frame != "hacf":
        ap.error("--equivariance-weight needs --frame hacf (a heading-frame model is not "
                 "rotation-equivariant)")
    if a.select_by == "trajectory" and not a.val_runs:
        ap.error("--select-by trajectory needs --val-runs RUNS.mcap (simulate --batch --split val)")
    if a.score_every < 1:
        ap.error("--score-every must be >= 1")
    if a.frame == "heading":
        a.augment = False
    return a


def seed_everything(seed: int, device: torch.device) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    torch.use_deterministic_algorithms(True, warn_only=True)
    if device.type == "cuda":
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False


def rotate_vectors(v: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Rotate planar vectors [B, 2] by +theta [B] about z."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], dim=1)


def rotate_batch(x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor):
    """Rotate acc xy, gyr xy (channels 0,1 and 3,4) and the target by +theta about z."""
    c = torch.cos(theta)
    s = torch.sin(theta)
    cx, sx = c[:, None], s[:, None]
    out = x.clone()
    for i in (0, 3):
        a, b = x[:, i], x[:, i + 1]
        out[:, i] = cx * a - sx * b
        out[:, i + 1] = sx * a + cx * b
    return out, rotate_vectors(y, theta)


def equivariance_loss(model: nn.Module, x: torch.Tensor, pred: torch.Tensor,
                      theta: torch.Tensor) -> torch.Tensor:
    """RIO's rotation-equivariance loss, per component: MSE between f(R x) and R f(x), R the
    rotation by theta about z (acc xy and gyr xy turned); zero for an equivariant model."""
    xr, _ = rotate_batch(x, torch.zeros_like(pred), theta)
    return torch.mean((model(xr) - rotate_vectors(pred, theta)) ** 2)


@torch.no_grad()
def evaluate(model: nn.Module, x: torch.Tensor, y: torch.Tensor, batch: int = 1024) -> float:
    """Mean squared error per component over all windows (eval mode, no augmentation)."""
    model.eval()
    total = 0.0
    for i in range(0, x.shape[0], batch):
        pred = model(x[i:i + batch])
        total += float(torch.sum((pred - y[i:i + batch]) ** 2))
    return total / (2 * x.shape[0])


def rmse_from_mse(mse: float) -> float:
    """RMSE of the velocity error vector, sqrt(mean |v_hat - v|^2), from the per-component MSE."""
    return math.sqrt(2.0 * mse)


def _rel(path: str) -> str:
    try:
        r = os.path.relpath(path)
    except ValueError:
        return path
    return path if r.startswith("..") else r


def _shown_path(path: str, placeholder: str) -> str:
    """A path fit for a log or card: relative to the working directory, or a placeholder."""
    r = _rel(path)
    return placeholder if os.path.isabs(r) else r


def reproduce_command(args: argparse.Namespace, epochs: int, device: torch.device) -> str:
    data = _shown_path(args.data, "DATA_DIR")
    out = _shown_path(args.out, "OUT_DIR")
    parts = ["python training/train.py", f"--data {data}", f"--out {out}", f"--frame {args.frame}",
             f"--width {args.width:g}", f"--dropout {args.dropout:g}",
             f"--batch-size {args.batch_size}", f"--lr {args.lr:g}", f"--epochs {epochs}",
             f"--patience {args.patience}", f"--seed {args.seed}", f"--device {device.type}"]
    if args.steps_per_epoch:
        parts.append(f"--steps-per-epoch {args.steps_per_epoch}")
    if not args.augment and args.frame == "hacf":
        parts.append("--no-augment")
    if args.threads:
        parts.append(f"--threads {args.threads}")
    if args.norm != "batch":
        parts.append(f"--norm {args.norm}")
    if args.equivariance_weight:
        parts.append(f"--equivariance-weight {args.equivariance_weight:g}")
    if args.val_runs:
        parts.append("--val-runs " + " ".join(_shown_path(r, "VAL_RUN") for r in args.val_runs))
        parts.append(f"--score-every {args.score_every} --select-by {args.select_by}")
    return " ".join(parts)


def run_identity(args: argparse.Namespace, manifest_sha: str) -> dict:
    return {"frame": args.frame, "width": args.width, "dropout": args.dropout,
            "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
            "augment": bool(args.augment), "steps_per_epoch": args.steps_per_epoch,
            "manifest_sha256": manifest_sha, "norm": args.norm,
            "equivariance_weight": args.equivariance_weight,
            "val_runs": sorted(os.path.basename(r) for r in args.val_runs)}


def train(args: argparse.Namespace) -> dict:
    t_start = time.monotonic()
    say = (lambda *_: None) if args.quiet else (lambda *m: print(*m, flush=True))

    device = select_device(args.device)
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    set_threads(args.threads)
    seed_everything(args.seed, device)

    manifest = load_manifest(args.data)
    for w in manifest.warnings:
        print(f"warning: {w}", file=sys.stderr)
    manifest_sha = file_sha256(os.path.join(args.data, MANIFEST))
    summary = manifest.summary()
    if summary["train"]["windows"] == 0:
        raise TrainingError(f"{os.path.join(args.data, MANIFEST)}: no training windows (no run "
                            "with split 'train', or all such runs are empty). Fix: mark runs "
                            "as split 'train' in the export")
    if summary["val"]["windows"] == 0:
        raise TrainingError(f"{os.path.join(args.data, MANIFEST)}: no validation windows (no run "
                            "with split 'val'). Fix: mark at least one whole run as split 'val' "
                            "in the export; validation is split by run")

    if args.val_runs:
        # before any training: a scorer that cannot run would stop the run at its first score
        missing = [r for r in [args.piggyback, *args.val_runs] if not os.path.isfile(r)]
        if missing:
            raise TrainingError(f"--piggyback / --val-runs: no such file {missing[0]}. Fix: build "
                                "the binary (cargo build -p piggyback) and pass the validation "
                                "runs' recordings (simulate --batch --split val)")
    xtr, ytr = load_split(manifest, "train", args.frame)
    xva, yva = load_split(manifest, "val", args.frame)
    xte, yte = load_split(manifest, "test", args.frame)
    say(f"data: train {len(xtr)} windows / {summary['train']['runs']} runs, "
        f"val {len(xva)} / {summary['val']['runs']}, test {len(xte)} / {summary['test']['runs']}; "
        f"frame {args.frame}, device {device.type}, threads {torch.get_num_threads()}")
    xtr_t, ytr_t = torch.from_numpy(xtr).to(device), torch.from_numpy(ytr).to(device)
    xva_t, yva_t = torch.from_numpy(xva).to(device), torch.from_numpy(yva).to(device)

    model = ResNet1D(window=manifest.window, width=args.width, dropout=args.dropout,
                     norm=args.norm).to(device)
    optim = torch.optim.Adam(model.parameters(), lr=args.lr)
    loss_fn = nn.MSELoss()
    gen = torch.Generator(device="cpu")
    gen.manual_seed(args.seed)

    os.makedirs(args.out, exist_ok=True)
    last_path = os.path.join(args.out, "last.pt")
    best_path = os.path.join(args.out, "best.pt")
    best_traj_path = os.path.join(args.out, "best-trajectory.pt")
    candidate_onnx = os.path.join(args.out, "candidate.onnx")
    log_path = os.path.join(args.out, "log.json")
    identity = run_identity(args, manifest_sha)

    epoch = 0
    best = {"epoch": None, "val_loss": math.inf}
    best_traj = {"epoch": None, "val_rte_m": math.inf}
    bad_epochs = 0
    history: list[dict] = []
    finished = None
    if args.resume:
        if not os.path.isfile(last_path):
            raise TrainingError(f"{last_path}: nothing to resume. Fix: drop --resume to start "
                                "a new run in this folder")
        ck = load_checkpoint(last_path)
        had = {k: ck["identity"].get(k, IDENTITY_DEFAULTS.get(k)) for k in IDENTITY_KEYS}
        changed = {k: (had[k], identity[k]) for k in IDENTITY_KEYS if had[k] != identity[k]}
        if changed:
            desc = ", ".join(f"{k}: was {a!r}, now {b!r}" for k, (a, b) in changed.items())
            raise TrainingError(f"{last_path}: cannot resume, the run's settings changed ({desc}). "
                                "Fix: resume with the original settings and data, or use a new --out")
        model.load_state_dict(ck["model"])
        optim.load_state_dict(ck["optimizer"])
        gen.set_state(ck["rng"]["generator"])
        torch.set_rng_state(ck["rng"]["torch"])
        if device.type == "cuda" and ck["rng"].get("cuda") is not None:
            torch.cuda.set_rng_state(ck["rng"]["cuda"])
        epoch, best, bad_epochs = ck["epoch"], ck["best"], ck["bad_epochs"]
        best_traj = ck.get("best_trajectory", best_traj)
        history = ck["history"]
        # Re-decide whether the run is over with this invocation's --epochs and --patience,
        # so a finished run can be extended by resuming with a larger limit.
        finished = None
        say(f"resumed after epoch {epoch} (best val loss {best['val_loss']:.6g} at epoch "
            f"{best['epoch']})")
    elif os.path.exists(last_path):
        raise TrainingError(f"{last_path}: this folder already holds a training run. Fix: pass "
                            "--resume to continue it, or choose another --out")

    log_extra: dict = {}

    def score_checkpoint(ck: dict) -> dict:
        """A candidate as the product runs it: exported, through the Rust stage, on --val-runs."""
        from export_onnx import export_onnx
        export_onnx(ck, candidate_onnx)
        kind = "rio" if args.equivariance_weight > 0 else args.frame
        return score(args.piggyback, candidate_onnx, kind, args.val_runs, config=args.eval_config)

    def keep_best_trajectory(ck: dict, traj: dict, val_loss: float) -> dict:
        """Saves `ck` as best-trajectory.pt; the log's record of it."""
        atomic_torch_save(best_traj_path, {**ck, "val_loss": val_loss, "val_rte_m": traj["rte_m"]})
        return {"epoch": ck["epoch"], "val_rte_m": traj["rte_m"],
                "val_rte_metric_m": traj["rte_metric_m"], "row": traj["row"],
                "runs": traj["runs"], "val_loss": val_loss, "val_rmse": rmse_from_mse(val_loss)}

    def write_log():
        atomic_write_json(log_path, {**log_extra,
            "reproduce": reproduce_command(args, epoch, device),
            "format": "piggyback-train-log", "version": 1,
            "config": {**vars(args), "data": _shown_path(args.data, "DATA_DIR"),
                       "out": _shown_path(args.out, "OUT_DIR")},
            "identity": identity,
            "data": {"manifest_sha256": manifest_sha, "window": manifest.window,
                     "sample_rate_hz": manifest.sample_rate_hz,
                     "splits": {s: {k: v for k, v in d.items()} for s, d in summary.items()}},
            "model": {"arch": "resnet1d-ronin", **model.config(),
                      "parameters": parameter_count(model)},
            "device": device.type, "threads": torch.get_num_threads(),
            "epochs": history, "best": best, "finished": finished,
            "best_trajectory": best_traj if args.val_runs else None,
            "selected_by": args.select_by,
        })

    n = xtr_t.shape[0]
    if n < 2:
        raise TrainingError(f"{os.path.join(args.data, MANIFEST)}: only {n} training window(s). "
                            "Fix: export more training data")
    steps_full = n // args.batch_size + (1 if n % args.batch_size >= 2 else 0)
    steps = min(steps_full, args.steps_per_epoch) if args.steps_per_epoch else steps_full
    budget = args.max_minutes * 60.0 if args.max_minutes is not None else None
    # Expected length of the next epoch, so the budget check does not start one it must cut.
    last_epoch_s = float(history[-1]["seconds"]) if history else 0.0

    while finished is None:
        if epoch >= args.epochs:
            finished = "max epochs"
            break
        if bad_epochs >= args.patience:
            finished = "early stopping"
            break
        if budget is not None and time.monotonic() - t_start + last_epoch_s > budget:
            finished = "time budget"
            break
        # An epoch cut short by the budget is never saved: last.pt stays at the previous epoch.
        t0 = time.monotonic()
        model.train()
        perm = torch.randperm(n, generator=gen)
        total = torch.zeros((), device=device)
        count, aborted = 0, False
        for step in range(steps):
            idx = perm[step * args.batch_size:(step + 1) * args.batch_size]
            idx_d = idx.to(device)
            xb, yb = xtr_t[idx_d], ytr_t[idx_d]
            if args.augment:
                theta = (torch.rand(idx.shape[0], generator=gen) * 2 - 1) * math.pi
                xb, yb = rotate_batch(xb, yb, theta.to(device))
            optim.zero_grad(set_to_none=True)
            pred = model(xb)
            loss = loss_fn(pred, yb)
            if args.equivariance_weight > 0:
                phi = (torch.rand(idx.shape[0], generator=gen) * 2 - 1) * math.pi
                loss = loss + args.equivariance_weight * equivariance_loss(model, xb, pred,
                                                                           phi.to(device))
            loss.backward()
            optim.step()
            total += loss.detach() * idx.shape[0]
            count += idx.shape[0]
            if budget is not None and time.monotonic() - t_start > budget:
                aborted = True
                break
        if aborted:
            finished = "time budget"
            say(f"time budget reached during epoch {epoch + 1}; that epoch is discarded "
                f"(resume repeats it)")
            break
        epoch += 1
        train_loss = float(total) / max(count, 1)
        train_s = time.monotonic() - t0
        val_loss = evaluate(model, xva_t, yva_t)
        seconds = time.monotonic() - t0
        last_epoch_s = seconds
        improved = val_loss < best["val_loss"]
        if improved:
            best = {"epoch": epoch, "val_loss": val_loss, "val_rmse": rmse_from_mse(val_loss)}
            bad_epochs = 0
        else:
            bad_epochs += 1
        rec = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
               "val_rmse": rmse_from_mse(val_loss), "seconds": round(seconds, 3),
               "train_seconds": round(train_s, 3), "val_seconds": round(seconds - train_s, 3),
               "windows": count,
               "train_seconds_per_10k_windows": round(train_s * 1e4 / max(count, 1), 3),
               "best": improved}
        history.append(rec)
        say(f"epoch {epoch:4d}  train {train_loss:.6g}  val {val_loss:.6g}  "
            f"val rmse {rec['val_rmse']:.4f} m/s  {seconds:.1f}s{'  *' if improved else ''}")

        state_common = {"kind": CHECKPOINT_KIND, "model_config": model.config(),
                        "frame": args.frame, "sample_rate_hz": manifest.sample_rate_hz,
                        "epoch": epoch, "identity": identity}
        weights = {k: v.detach().cpu() for k, v in model.state_dict().items()}
        if improved:
            atomic_torch_save(best_path, {**state_common, "model": weights, "val_loss": val_loss})
        if bad_epochs >= args.patience:
            finished = "early stopping"
        elif epoch >= args.epochs:
            finished = "max epochs"
        if args.val_runs and (epoch % args.score_every == 0 or finished is not None):
            t1 = time.monotonic()
            traj = score_checkpoint({**state_common, "model": weights})
            rec["val_rte_m"] = traj["rte_m"]
            rec["val_rte_metric_m"] = traj["rte_metric_m"]
            rec["score_seconds"] = round(time.monotonic() - t1, 3)
            last_epoch_s = seconds + rec["score_seconds"]
            rec["best_trajectory"] = traj["rte_m"] < best_traj["val_rte_m"]
            if rec["best_trajectory"]:
                best_traj = keep_best_trajectory({**state_common, "model": weights}, traj,
                                                 val_loss)
            say(f"           {traj['row']} on {traj['runs']} validation run(s): RTE@1 m "
                f"{traj['rte_m']:.3f} m{'  *' if rec['best_trajectory'] else ''}")
        atomic_torch_save(last_path, {
            **state_common,
            "model": weights,
            "optimizer": optim.state_dict(),
            "rng": {"generator": gen.get_state(), "torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state() if device.type == "cuda" else None},
            "best": best, "bad_epochs": bad_epochs, "history": history, "finished": finished,
            "best_trajectory": best_traj,
        })
        write_log()

    if finished != "time budget" and os.path.isfile(last_path):
        # Record the reason in last.pt too, so a later --resume knows the run is complete.
        ck = load_checkpoint(last_path)
        if ck.get("finished") != finished:
            ck["finished"] = finished
            atomic_torch_save(last_path, ck)
    say(f"stopped: {finished}; best val loss {best['val_loss']:.6g} "
        f"(rmse {best.get('val_rmse', float('nan')):.4f} m/s) at epoch {best['epoch']}")

    result = {"finished": finished, "epochs": epoch, "best": best, "out": args.out}
    if args.val_runs and best["epoch"] is not None and "val_rte_m" not in best:
        # the lowest validation loss's trajectory too, so the card gives both
        at = next((e for e in history if e["epoch"] == best["epoch"]), {})
        if "val_rte_m" in at:
            best["val_rte_m"], best["val_rte_metric_m"] = at["val_rte_m"], at["val_rte_metric_m"]
        else:
            ckb = load_checkpoint(best_path)
            traj = score_checkpoint(ckb)
            best["val_rte_m"], best["val_rte_metric_m"] = traj["rte_m"], traj["rte_metric_m"]
            if traj["rte_m"] < best_traj["val_rte_m"]:
                best_traj = keep_best_trajectory(ckb, traj, best["val_loss"])
        say(f"best validation loss (epoch {best['epoch']}): RTE@1 m {best['val_rte_m']:.3f} m")
    if args.val_runs:
        result["best_trajectory"] = best_traj
        say(f"best trajectory: RTE@1 m {best_traj['val_rte_m']:.3f} m at epoch "
            f"{best_traj['epoch']} (the best validation loss was epoch {best['epoch']})")
    # the checkpoint that is exported
    if args.select_by == "trajectory":
        chosen, chosen_path = best_traj, best_traj_path
    else:
        chosen, chosen_path = best, best_path
    if chosen["epoch"] is not None and len(xte):
        ckb = load_checkpoint(chosen_path)
        mb = ResNet1D(**ckb["model_config"]).to(device)
        mb.load_state_dict(ckb["model"])
        test_loss = evaluate(mb, torch.from_numpy(xte).to(device), torch.from_numpy(yte).to(device))
        chosen["test_loss"] = test_loss
        chosen["test_rmse"] = rmse_from_mse(test_loss)
        say(f"test (exported epoch {chosen['epoch']}): loss {test_loss:.6g}, "
            f"rmse {chosen['test_rmse']:.4f} m/s")
    result["reproduce"] = reproduce_command(args, epoch, device)
    if finished is not None or best["epoch"] is not None:
        write_log()

    if args.export and chosen["epoch"] is not None:
        from check_onnx import DEFAULT_TOL, compare
        from export_onnx import export_onnx
        from make_card import write_card

        ckb = load_checkpoint(chosen_path)
        onnx_path = os.path.join(args.out, "model.onnx")
        export_onnx(ckb, onnx_path)
        worst, _ = compare(onnx_path, ckb)
        say(f"exported {onnx_path} ({os.path.getsize(onnx_path)} bytes); onnxruntime vs torch "
            f"max abs diff {worst:.3g}")
        if not worst <= DEFAULT_TOL:
            raise TrainingError(f"{onnx_path}: onnxruntime and torch disagree by {worst:.3g} "
                                f"(> {DEFAULT_TOL:g})")
        result["onnx"] = onnx_path
        result["onnx_max_abs_diff"] = worst
        log_extra["onnx_check"] = {"max_abs_diff": worst, "tolerance": DEFAULT_TOL}
        write_log()
        card = write_card(args.out)
        result["card"] = card
        say(f"wrote {card}")
    result["seconds"] = time.monotonic() - t_start
    return result


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        train(args)
    except (TrainingError, DatasetError, ScoreError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
