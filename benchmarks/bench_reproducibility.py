"""How often a fresh process trains a different network from the same seed, with and without
the vector-math warm-up of `ualpr.reproducibility` (pytorch/pytorch#188792).

A trial is one fresh `ualpr benchmark` process running Standard alone on the smoke worlds:
generate them, train the smoke MinkLoc3D (4 epochs), evaluate, as CI's smoke benchmark starts.
A busy-looping process runs beside it, because the race needs the two cores to compete. Trials
alternate between the code as it is and the code with `warm_up_vector_math` replaced by a
no-op (the baseline). A trial "differs" when its trained weights differ from the most common
result of all trials. The last line is JSON.

    python benchmarks/bench_reproducibility.py [--trials 8] [--no-load]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "configs" / "benchmark" / "smoke.yaml"
BUSY = "import time\nwhile True:\n    t = time.time()\n    while time.time() - t < 0.05: pass\n" \
       "    time.sleep(0.03)\n"
CHILD = """
import sys
import ualpr.reproducibility as r
if sys.argv[1] == "baseline":
    r.warm_up_vector_math = lambda: None
from ualpr.cli import main
sys.exit(main(sys.argv[2:]))
"""


def standard_only_config(folder: Path) -> Path:
    """The smoke benchmark reduced to Standard, with absolute paths."""
    cfg = yaml.safe_load(SMOKE.read_text())
    cfg["data"]["worlds"] = str((SMOKE.parent / cfg["data"]["worlds"]).resolve())
    cfg["network"] = str((SMOKE.parent / cfg["network"]).resolve())
    cfg["methods"] = {"standard": {}}
    cfg["runtime"] = {"database": 20, "queries": 1, "rounds": 1}
    for key in ("ablation", "architectures"):
        cfg.pop(key, None)
    path = folder / "standard_only.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def weights_hash(model: Path) -> str:
    state = torch.load(model, weights_only=True)
    h = hashlib.sha1()
    for name in sorted(state):
        h.update(name.encode())
        h.update(state[name].contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


def trial(variant: str, config: Path, out: Path) -> str:
    subprocess.run([sys.executable, "-c", CHILD, variant, "benchmark", "--config", str(config),
                    "--out", str(out), "-q"], check=True, capture_output=True, text=True)
    return weights_hash(out / "runs" / "smoke_town" / "standard" / "model.pt")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=8, help="trials per variant")
    parser.add_argument("--no-load", action="store_true", help="no busy process beside")
    args = parser.parse_args()
    results: dict[str, list[str]] = {"warm-up": [], "baseline": []}
    with tempfile.TemporaryDirectory() as tmp:
        config = standard_only_config(Path(tmp))
        busy = None if args.no_load else subprocess.Popen([sys.executable, "-c", BUSY])
        try:
            for i in range(args.trials):
                for variant in results:
                    results[variant].append(trial(variant, config, Path(tmp) / f"{variant}{i}"))
                    print(f"trial {i + 1}/{args.trials} {variant:8s} {results[variant][-1]}",
                          flush=True)
        finally:
            if busy is not None:
                busy.kill()
    common = Counter(h for hs in results.values() for h in hs).most_common(1)[0][0]
    differing = {v: sum(h != common for h in hs) for v, hs in results.items()}
    for variant, hs in results.items():
        print(f"{variant:8s}: {differing[variant]} of {len(hs)} trials trained another network "
              f"({len(set(hs))} distinct results)")
    print(json.dumps({"trials": args.trials, "load": not args.no_load,
                      "differing_warm_up": differing["warm-up"],
                      "differing_baseline": differing["baseline"]}))


if __name__ == "__main__":
    main()
