"""Montezuma two-room KL protocol (Sec. 5.1.2 of Liu & Liu) for every estimator.

    python recipes/novelty_montezuma.py --out runs/two_room          # full run: 3 seeds
    python recipes/novelty_montezuma.py --quick --out /tmp/two_room  # a minute or two

D1: random play in room 1 (the start room); D2: random play in room 0, reached
by writing the room byte of the RAM after each reset. Each set is split in
halves a / b. Writes results.json, results.md and hist_<estimator>.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from torchrl_adventurer.novelty import make_estimator
from torchrl_adventurer.trainers.adventurer import code_version
from torchrl_adventurer.validation import room_frames, two_room_protocol

ESTIMATORS = {
    "B(s) alpha=0.5": ("bigan", {"alpha": 0.5}),
    "B(s) alpha=0.7": ("bigan", {"alpha": 0.7}),
    "B(s) alpha=0.9": ("bigan", {"alpha": 0.9}),
    "L_G (alpha=1)": ("bigan_lg", {}),
    "L_D (alpha=0)": ("bigan_ld", {}),
    "RND": ("rnd", {}),
    "VAE": ("vae", {}),
    "GAEX": ("gaex", {}),
}
QUICK_NETS = {"channels": (8, 16, 16), "hidden": 64, "latent_dim": 16}


def _histograms(name: str, runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3))
    for ax, setting, sets in (
        (axes[0], "setting1", ("d1a", "d1b", "d2b")),
        (axes[1], "setting2", ("d1a", "d1b", "d2a", "d2b")),
    ):
        res = runs[0][setting]
        lo, hi = res["range"]
        for key in sets:
            ax.hist(
                (np.array(res["scores"][key]) - lo) / (hi - lo),
                bins=50,
                range=(0, 1),
                alpha=0.5,
                label=key.upper(),
                density=True,
            )
        ax.set_title(f"{name}: {setting} (metric {res['metric']:.3f})", fontsize=8)
        ax.set_xlabel("normalised novelty")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/two_room")
    p.add_argument("--quick", action="store_true", help="small sets, nets and budgets, one seed")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--frames", type=int, default=2000, help="frames per room (split in halves)")
    p.add_argument("--steps", type=int, default=200, help="estimator updates of batch 64")
    args = p.parse_args(argv)
    if args.quick:
        args.seeds, args.frames, args.steps = 1, 256, 30
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    d1, d2 = room_frames(1, args.frames, seed=0), room_frames(0, args.frames, seed=1)
    results = {
        "protocol": {
            "room_1": 1,
            "room_2": 0,
            "frames_per_room": args.frames,
            "steps": args.steps,
            "batch_size": 64,
            "seeds": args.seeds,
            "bins": 50,
            "kl": "histograms of scores min-max normalised over the setting's four sets, 50 bins, +1e-3 per bin, nats",
        },
        "code": code_version(),
        "estimators": {},
    }
    for label, (name, kwargs) in ESTIMATORS.items():
        kw = {**kwargs, **(QUICK_NETS if args.quick else {})}
        runs = [
            two_room_protocol(
                lambda name=name, kw=kw: make_estimator(name, (1, 84, 84), **kw), d1, d2, steps=args.steps, seed=s
            )
            for s in range(args.seeds)
        ]
        entry = {}
        for setting in ("setting1", "setting2"):
            vals = [r[setting]["metric"] for r in runs]
            entry[setting] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "per_seed": vals}
        results["estimators"][label] = entry
        _histograms(label, runs, out / f"hist_{name}{'_' + str(kwargs['alpha']) if 'alpha' in kwargs else ''}.png")
        print(
            f"{label}: setting 1 {entry['setting1']['mean']:.3f} +- {entry['setting1']['std']:.3f}, "
            f"setting 2 {entry['setting2']['mean']:.3f} +- {entry['setting2']['std']:.3f}",
            flush=True,
        )
    (out / "results.json").write_text(json.dumps(results, indent=2))
    lines = [
        "| estimator | setting 1: KL(D1b‖D1a) − KL(D2b‖D1a) ↓ | setting 2: KL(D1b‖D1a) + KL(D2b‖D2a) ↓ |",
        "|---|---|---|",
    ]
    for label, e in results["estimators"].items():
        lines.append(
            f"| {label} | {e['setting1']['mean']:.3f} ± {e['setting1']['std']:.3f} | "
            f"{e['setting2']['mean']:.3f} ± {e['setting2']['std']:.3f} |"
        )
    (out / "results.md").write_text("\n".join(lines) + "\n")
    return results


if __name__ == "__main__":
    main()
