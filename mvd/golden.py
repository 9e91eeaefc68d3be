"""The learner's golden checksums: the math of the update, pinned to stored numbers.

The design in full: docs/design/mvd.golden.md.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from mvd.config import Precision

GOLDEN_PATH = Path(__file__).with_name("golden.json")
UPDATES = 4
"""Updates per configuration: covers the actor/α and target steps (every 2nd) twice."""
BATCH = 8
RTOL = {
    "float32": {"update 0": 1e-4, "|Δθ|": 3e-3, "later": 5e-2},
    "bfloat16": {"update 0": 3e-3, "|Δθ|": 1e-2, "later": 1e-1},
}
"""Relative tolerances per precision and kind of entry: the update-0 statistics (losses at the
initial parameters: any change to a loss shows here), the norms of the parameter changes (the
optimiser structure and steps) and the statistics of the later updates (which amplify Adam's
sign-like first steps: loose). Set from the noise between 1 and 2 threads on this CPU, which
was below a fifth of each."""
ATOL_SCALE = 1e-3
"""Entries smaller than this are compared at this scale (a loss near 0 has no relative size)."""


def _configs() -> dict[str, tuple[Any, Any]]:
    """name -> (AgentConfig, ObsSpec) of the production presets, batch `BATCH`."""
    from mvd.config import preset
    from mvd.types import ObsSpec

    panda = preset("panda-reach").agent
    soccer = preset("metaworld-soccer").agent
    specs = {
        "sac_ae-mvd": (
            panda,
            ObsSpec(("first_person", "third_person_front", "third_person_side"), (3, 84, 84), 3),
        ),
        "drq-mvd": (soccer, ObsSpec(("first_person", "third_person"), (9, 84, 84), 4, 4)),
    }
    out = {}
    for name, (agent_cfg, spec) in specs.items():
        precisions: tuple[tuple[Precision, bool], ...] = (("float32", False), ("bfloat16", True))
        for prec, cl in precisions:
            cfg = replace(agent_cfg, batch_size=BATCH, precision=prec, channels_last=cl, threads=1)
            out[f"{name}-{prec}"] = (cfg, spec)
    return out


def _batch(spec: Any, seed: int) -> Any:
    from mvd.types import random_batch

    return random_batch(spec, BATCH, seed, reward_shift=-1.0)  # rewards in [-1, 0): Reach's


def _run(cfg: Any, spec: Any) -> dict[str, Any]:
    from mvd.agents import make_agent

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    stats: list[dict[str, float]] = []
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            agent = make_agent(cfg, spec, seed=7)
            groups = agent.parameter_groups()
            init = {k: [p.detach().clone() for p in ps] for k, ps in groups.items()}
            for i in range(UPDATES):
                stats.append(agent.update(_batch(spec, seed=i)).to_floats())
    finally:
        torch.set_num_threads(before)
    delta_norm: dict[str, float] = {}
    digest = hashlib.sha256()
    for name in sorted(groups):
        sq = sum(
            float((p.detach().double() - p0.double()).pow(2).sum())
            for p, p0 in zip(groups[name], init[name], strict=True)
        )
        delta_norm[name] = sq**0.5
        for p in groups[name]:
            digest.update(name.encode())
            digest.update(p.detach().contiguous().numpy().tobytes())
    return {"sha256": digest.hexdigest(), "stats": stats, "delta_norm": delta_norm}


def computable() -> list[str]:
    """The golden configurations this machine can compute: the bf16 ones need a CPU whose oneDNN
    has bf16 convolutions (`mvd.kernels.resolve_precision`; an AVX2-only CPU has none)."""
    from mvd.config import ConfigError
    from mvd.kernels import resolve_precision

    names = []
    for name, (cfg, _) in _configs().items():
        try:
            resolve_precision(cfg.precision, cfg.device)
        except ConfigError:
            continue
        names.append(name)
    return names


def compute(names: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """Fingerprints and exact digests of the golden configurations `names` (default: all; a few
    seconds)."""
    configs = _configs()
    return {name: _run(*configs[name]) for name in (list(configs) if names is None else names)}


def stored() -> dict[str, dict[str, Any]]:
    """The values stored in the repo (`golden.json`)."""
    data: dict[str, Any] = json.loads(GOLDEN_PATH.read_text())
    return dict(data["configs"])


def stored_checksums() -> dict[str, str]:
    """The stored exact digests: configuration name -> sha256 hex."""
    return {k: str(v["sha256"]) for k, v in stored().items()}


def code_version() -> str:
    """A 12-hex-digit version of the update's math: the hash of the stored golden values."""
    blob = json.dumps(stored(), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def _entries(values: dict[str, Any]) -> dict[str, float]:
    """Flat view of one configuration's fingerprint: name -> number."""
    out = {f"update {i} {k}": v for i, st in enumerate(values["stats"]) for k, v in st.items()}
    out.update({f"|Δθ| {k}": v for k, v in values["delta_norm"].items()})
    return out


def compare(got: dict[str, dict[str, Any]], want: dict[str, dict[str, Any]]) -> list[str]:
    """Mismatches between computed and stored values, one line each (empty: they agree)."""
    problems = []
    if set(got) != set(want):
        problems.append(f"configurations {sorted(got)} != stored {sorted(want)}")
    for name in sorted(set(got) & set(want)):
        tols = RTOL["bfloat16" if name.endswith("bfloat16") else "float32"]
        g, w = _entries(got[name]), _entries(want[name])
        if set(g) != set(w):
            problems.append(f"{name}: entries {sorted(set(g) ^ set(w))} differ from the stored")
            continue
        for key in sorted(g):
            kind = next((k for k in ("update 0", "|Δθ|") if key.startswith(k)), "later")
            rtol = tols[kind]
            if abs(g[key] - w[key]) > rtol * max(abs(w[key]), ATOL_SCALE):
                problems.append(f"{name} {key}: {g[key]:.7g} != stored {w[key]:.7g} (rtol {rtol})")
    return problems


def write(values: dict[str, dict[str, Any]]) -> None:
    text = {
        "about": "Golden values of the learner update (mvd/golden.py). Regenerate on purpose "
        "with `python -m mvd.golden --write` after a change to the math, and say so in the "
        "commit message: a running learning study refuses to resume across a change.",
        "updates": UPDATES,
        "batch": BATCH,
        "torch": torch.__version__,
        "configs": values,
    }
    GOLDEN_PATH.write_text(json.dumps(text, indent=1, sort_keys=True) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="store the computed values")
    args = ap.parse_args()
    names = computable()
    missing = sorted(set(_configs()) - set(names))
    if args.write and missing:
        raise SystemExit(
            f"cannot write {GOLDEN_PATH.name} here: {missing} need bf16 convolutions this CPU "
            "lacks; write it on a machine that computes every configuration"
        )
    got = compute(names)
    if args.write:
        write(got)
        print(f"wrote {GOLDEN_PATH} (code version {code_version()})")
        return
    want = stored()
    problems = compare(got, {k: want[k] for k in got})
    print("\n".join(problems) or f"golden values match (code version {code_version()})")
    if missing:
        print(f"not computed on this CPU (no bf16 convolutions): {', '.join(missing)}")


if __name__ == "__main__":
    main()
