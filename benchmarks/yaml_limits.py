"""How long a hostile scenario file takes to be refused, beside a normal one.

Each input is written to a temporary folder and loaded with ``load_scenario`` ``--repeats``
times in this process (the model parse is cached after the first load); per input it
prints the wall time of one load in ms as mean, p50, p99 and max, its ratio (mean) to the
peer (scenarios/default.yaml, measured in the same run), and the first words of the error:

  default.yaml         the peer: the project's default scenario (accepted)
  laughs-9             a 9-level "billion laughs" (414 bytes, 9**9 strings expanded)
  nested-20000         a list nested 20,000 deep
  50-MiB               a 50 MiB file (refused before it is read)
  values-at-limit      a 256 KiB flat list (refused at the 10,000th value)
  pulses-at-limit      256 KiB of torque pulses (refused at the 10,000th value)
  int-at-limit         a 256 KiB base-60 integer 1:1:...:1 (refused before it is computed)

    .venv/bin/python benchmarks/yaml_limits.py               # 5 loads each
    .venv/bin/python benchmarks/yaml_limits.py --repeats 20
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drake_arm.scenario import ScenarioError, load_scenario  # noqa: E402
from drake_arm.yaml_input import MAX_YAML_BYTES  # noqa: E402


def _laughs(levels: int) -> str:
    text = 'a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n'
    for k in range(1, levels):
        name, previous = chr(ord("a") + k), chr(ord("a") + k - 1)
        text += f"{name}: &{name} [{', '.join([f'*{previous}'] * 9)}]\n"
    return text


def _inputs(folder: Path) -> dict[str, Path]:
    pulse = "  - {start: 1.0, duration: 0.1, torque: [1.0, 2.0]}\n"
    head = "duration: 1\nfaults:\n  torque_pulses:\n"
    texts = {
        "laughs-9": _laughs(9),
        "nested-20000": "name: " + "[" * 20_000 + "]" * 20_000 + "\n",
        "values-at-limit": "initial_state: [0" + ",0" * (MAX_YAML_BYTES // 2 - 20) + "]\n",
        "pulses-at-limit": head + pulse * ((MAX_YAML_BYTES - len(head)) // len(pulse)),
        "int-at-limit": "seed: 1" + ":1" * (MAX_YAML_BYTES // 2 - 10) + "\n",
    }
    paths = {"default.yaml": ROOT / "scenarios" / "default.yaml"}
    for name, text in texts.items():
        paths[name] = folder / f"{name}.yaml"
        paths[name].write_text(text)
    paths["50-MiB"] = folder / "50-MiB.yaml"
    with open(paths["50-MiB"], "wb") as f:
        f.write(b"name: x\n")
        f.truncate(50 * 2**20)
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="loads per input (default 5)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        paths = _inputs(Path(folder))
        load_scenario(paths["default.yaml"])  # parse the model once (cached), untimed
        print(f"{'input':<17} {'bytes':>10} {'mean':>8} {'p50':>8} {'p99':>8} {'max':>8} "
              f"{'/peer':>7}  result (ms per load)")  # fmt: skip
        peer = None
        for name, path in paths.items():
            times, result = [], "accepted"
            for _ in range(args.repeats):
                start = time.perf_counter()
                try:
                    load_scenario(path)
                except ScenarioError as error:
                    result = str(error).split(": ", 1)[1][:60]
                times.append(1e3 * (time.perf_counter() - start))
            mean = float(np.mean(times))
            peer = mean if peer is None else peer
            p50, p99, worst = np.percentile(times, [50, 99, 100])
            print(f"{name:<17} {path.stat().st_size:>10,} {mean:>8.2f} {p50:>8.2f} "
                  f"{p99:>8.2f} {worst:>8.2f} {mean / peer:>7.1f}  {result}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
