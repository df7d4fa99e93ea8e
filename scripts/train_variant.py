"""Train one trainer variant (a preset plus overrides) for the learning-curve comparisons
in reports/training/: ``python scripts/train_variant.py NAME --preset reduced
--set algorithm=ppo --set num_envs=64 ...``. Writes runs/variants/NAME/ (checkpoints, logs,
val curve); ``--resume`` continues an interrupted one."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ditaeval.train.config import preset
from ditaeval.train.state import TrainOptions
from ditaeval.train.trainer import train


def parse_value(text: str):
    """An override's value: JSON (numbers, true/false, null) or else the plain string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name")
    parser.add_argument("--agent", default="mjolnir-o")
    parser.add_argument("--preset", default="reduced")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--root", default="runs/variants")
    parser.add_argument("--init-from", type=Path, default=None,
                        help="start from this checkpoint folder's weights (a continuation)")
    args = parser.parse_args()
    overrides = dict(item.split("=", 1) for item in args.set)
    config = preset(args.preset).with_overrides(**{k: parse_value(v) for k, v in overrides.items()})
    out = Path(args.root) / args.name
    command = " ".join(["python", "scripts/train_variant.py", *sys.argv[1:]])

    def progress(event: dict) -> None:
        if "validation" in event:
            val = event["validation"]
            print(f"{args.name}: {val['episodes']} episodes, {val['env_steps']} steps, "
                  f"update {val['update']}: SR {val['sr']:.3f} SPL {val['spl']:.3f}", flush=True)

    result = train(TrainOptions(agent=args.agent, config=config, out=out, seed=args.seed,
                                resume=args.resume, command=command, init_from=args.init_from), progress)
    print(f"{args.name}: best val SR {result.best_val_sr:.3f} after {result.episodes} episodes, "
          f"{result.wall_seconds:.0f} s", flush=True)


if __name__ == "__main__":
    main()
