"""RIO's adaptive test-time training (Cao et al., CVPR 2022), on windows and on trajectories.

    python training/rio_ttt.py --checkpoint OUT/best.pt --data DIR [--split test] [--k 5]
        [--steps 3] [--lr 1e-4] [--batch 32] [--quantile 0.9] [--json FILE] [--velocities VEL]

At run time RIO runs each batch of windows K times, turned by K angles about z, turns each
answer back and takes the mean (the RAE stage takes the per-axis median); the spread of the K
answers says how familiar the input is. When a batch's spread is above a threshold (its
`--quantile` on the validation windows), a few Adam steps on the rotation-consistency loss —
the spread itself, which needs no label — adapt the network before it answers; when a batch
is familiar again, the network is reset to its trained weights. GroupNorm (`train.py --norm
group`) is what makes this safe: no batch statistics drift while it adapts.

The stage cannot do this: tract has no gradients, so `piggyback eval --rio-model` runs RIO
without it (rows RIO (K=3), RIO (K=5)). This measures the velocity RMSE of each held-out run's
windows, in time order, with and without the adaptation. With `--velocities VEL` it also
writes each run's velocities, the adapted ensemble's to VEL/ttt and the plain one's to
VEL/plain, as the velocity files of `method = "recorded"`
(plugins/rae-odometry/src/recorded.rs): `piggyback eval --velocities VEL/ttt` then scores
them through the stage's own filter, by the same metric as every other row. That needs
windows exported with their times (any current `piggyback dataset export`; `--stride 5`, the
stage's, gives every emission a window within two samples).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

from common import TrainingError, load_checkpoint, model_from_checkpoint, set_threads  # noqa: E402
import dataset  # noqa: E402
from dataset import DatasetError, load_manifest, load_run, load_times  # noqa: E402
from train import rotate_batch, rotate_vectors  # noqa: E402


def ensemble(model: nn.Module, x: torch.Tensor, k: int):
    """The K answers turned back, [K, B, 2]: member i runs x turned by 2πi/K and its answer is
    turned by −2πi/K (the RAE stage's uniform angles)."""
    members = []
    for i in range(k):
        theta = torch.full((x.shape[0],), 2 * math.pi * i / k)
        xr, _ = rotate_batch(x, x.new_zeros(x.shape[0], 2), theta)
        members.append(rotate_vectors(model(xr), -theta))
    return torch.stack(members)


def spread(members: torch.Tensor) -> torch.Tensor:
    """Per window, the mean squared distance of the K answers from their mean, [B] (m²/s²):
    RIO's uncertainty, and the loss its test-time training minimises."""
    return torch.mean(torch.sum((members - members.mean(dim=0)) ** 2, dim=2), dim=0)


@torch.no_grad()
def spreads(model: nn.Module, x: torch.Tensor, k: int, batch: int) -> np.ndarray:
    """The mean spread of each batch of `batch` windows, in order."""
    model.eval()
    return np.array([float(spread(ensemble(model, x[i:i + batch], k)).mean())
                     for i in range(0, x.shape[0], batch)])


class AdaptiveTTT:
    """RIO's test-time training around a trained network: adapt on unfamiliar batches, reset
    on familiar ones."""

    def __init__(self, model: nn.Module, k: int, threshold: float, steps: int = 3,
                 lr: float = 1e-4) -> None:
        if k < 2:
            raise ValueError(f"k must be at least 2 (the spread of one answer is 0), got {k}")
        self.model = model
        self.k, self.threshold, self.steps, self.lr = k, threshold, steps, lr
        self.trained = copy.deepcopy(model.state_dict())
        self.optim = torch.optim.Adam(model.parameters(), lr=lr)
        self.adapted = False

    def reset(self) -> None:
        """Back to the trained weights, and a fresh optimiser."""
        self.model.load_state_dict(self.trained)
        self.optim = torch.optim.Adam(self.model.parameters(), lr=self.lr)
        self.adapted = False

    def predict(self, x: torch.Tensor):
        """The K answers for a batch of windows [B, 6, T] → ([K, B, 2], adapted on it?)."""
        self.model.eval()  # dropout off; GroupNorm has no running statistics to update
        with torch.no_grad():
            familiar = float(spread(ensemble(self.model, x, self.k)).mean()) <= self.threshold
        if familiar:
            if self.adapted:
                self.reset()
        else:
            for _ in range(self.steps):
                self.optim.zero_grad(set_to_none=True)
                loss = spread(ensemble(self.model, x, self.k)).mean()
                loss.backward()
                self.optim.step()
            self.adapted = True
        with torch.no_grad():
            return ensemble(self.model, x, self.k), not familiar


def run_windows(ttt: AdaptiveTTT | None, model: nn.Module, x: torch.Tensor, k: int,
                batch: int):
    """Every window of one run in time order, in batches: the K answers [K, N, 2] and the
    share of batches adapted (`ttt` None: the plain ensemble)."""
    members, adapted = [], 0
    for i in range(0, x.shape[0], batch):
        xb = x[i:i + batch]
        if ttt is None:
            model.eval()
            with torch.no_grad():
                members.append(ensemble(model, xb, k))
        else:
            m, a = ttt.predict(xb)
            members.append(m)
            adapted += int(a)
    n = max(1, math.ceil(x.shape[0] / batch))
    return torch.cat(members, dim=1), adapted / n


def write_velocities(path: str, t_ns: np.ndarray, members: torch.Tensor) -> None:
    """A velocity file of the K answers [K, N, 2]: their mean (RIO's combination) and their
    spread covariance (the RAE stage's, n − 1)."""
    m = members.detach().double().numpy()
    dataset.write_velocities(path, t_ns, m.mean(axis=0), dataset.spread_covariance(m))


def measure(ck: dict, manifest, split: str, k: int, steps: int, lr: float, batch: int,
            quantile: float, velocities: str | None = None) -> dict:
    """Per run of `split`: velocity RMSE with the plain ensemble and with the adaptation. With
    `velocities`, also each run's velocity files, `velocities/plain/<run>.velocities.csv` and
    `velocities/ttt/<run>.velocities.csv` (`piggyback eval --velocities` scores them)."""
    if ck["frame"] != "hacf":
        raise TrainingError(f"checkpoint frame {ck['frame']!r}: RIO needs a HACF model "
                            "(train.py --frame hacf)")
    val = [r for r in manifest.runs if r.split == "val"]
    runs = [r for r in manifest.runs if r.split == split]
    if not val or not runs:
        raise TrainingError(f"{manifest.root}: needs runs of split 'val' (the threshold) and "
                            f"{split!r} (the measure)")
    times = {r.name: load_times(manifest, r) for r in runs} if velocities else {}
    if velocities:
        for sub in ("plain", "ttt"):
            os.makedirs(os.path.join(velocities, sub), exist_ok=True)
    model = model_from_checkpoint(ck)
    xv = torch.from_numpy(np.concatenate([load_run(manifest, r)[0] for r in val]))
    threshold = float(np.quantile(spreads(model, xv, k, batch), quantile))
    out = {"k": k, "steps": steps, "lr": lr, "batch": batch, "quantile": quantile,
           "threshold_m2_s2": threshold, "runs": []}
    for r in runs:
        x, y = (torch.from_numpy(a) for a in load_run(manifest, r)[:2])
        plain_members, _ = run_windows(None, model, x, k, batch)
        ttt = AdaptiveTTT(copy.deepcopy(model), k, threshold, steps, lr)
        ttt_members, share = run_windows(ttt, ttt.model, x, k, batch)
        plain, adapted = plain_members.mean(dim=0), ttt_members.mean(dim=0)
        for sub, members in (("plain", plain_members), ("ttt", ttt_members)) if velocities else ():
            write_velocities(os.path.join(velocities, sub, f"{r.name}.velocities.csv"), times[r.name], members)
        rmse = lambda p: math.sqrt(float(torch.mean(torch.sum((p - y) ** 2, dim=1))))  # noqa: E731
        out["runs"].append({"run": r.name, "windows": int(x.shape[0]),
                            "rmse_plain": rmse(plain), "rmse_ttt": rmse(adapted),
                            "adapted_share": share})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="RIO's adaptive test-time training on held-out windows.")
    ap.add_argument("--checkpoint", required=True, help="best.pt of a HACF training run")
    ap.add_argument("--data", required=True, help="the window data set (manifest.json)")
    ap.add_argument("--split", default="test", help="the runs measured (the threshold: 'val')")
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3, help="Adam steps per unfamiliar batch")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--batch", type=int, default=32, help="windows per batch, in time order")
    ap.add_argument("--quantile", type=float, default=0.9,
                    help="the threshold: this quantile of the validation batches' spread")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", help="also write the result here")
    ap.add_argument("--velocities", metavar="DIR",
                    help="also write each run's velocities, plain and adapted, as DIR/plain and "
                         "DIR/ttt (for `piggyback eval --velocities`; needs windows exported "
                         "with their times)")
    a = ap.parse_args(argv)
    try:
        set_threads(a.threads)
        torch.manual_seed(0)
        res = measure(load_checkpoint(a.checkpoint), load_manifest(a.data), a.split, a.k,
                      a.steps, a.lr, a.batch, a.quantile, a.velocities)
    except (TrainingError, DatasetError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in res["runs"]:
        print(f"{r['run']}: {r['windows']} windows, velocity RMSE {r['rmse_plain']:.4f} → "
              f"{r['rmse_ttt']:.4f} m/s with TTT ({100 * r['adapted_share']:.0f} % of batches "
              "adapted)")
    n = len(res["runs"])
    mp = sum(r["rmse_plain"] for r in res["runs"]) / n
    mt = sum(r["rmse_ttt"] for r in res["runs"]) / n
    print(f"mean over {n} run(s): {mp:.4f} → {mt:.4f} m/s (K = {a.k}, threshold "
          f"{res['threshold_m2_s2']:.3g} m²/s²)")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
