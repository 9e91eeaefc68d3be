"""A trained policy in a standard format: safetensors weights, a JSON config, a model card.

The design in full: docs/design/mvd.export.md.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor

from mvd.agents.policy import Policy
from mvd.config import ConfigError, RunConfig, train_cameras
from mvd.types import ObsSpec

FORMAT = "mvd-policy"
BEST_FORMAT = "mvd-best-policy"
FORMAT_VERSION = 1
POLICY_FILE = "policy.safetensors"
CONFIG_FILE = "config.json"
CARD_FILE = "README.md"
BEST_POLICY_FILE = "best-policy.safetensors"
"""The best policy of a run: runs/<run>/checkpoints/best-policy.safetensors."""

Dtype = Literal["float32", "bfloat16"]
DTYPES: dict[str, torch.dtype] = {"float32": torch.float32, "bfloat16": torch.bfloat16}


class PolicyFileError(ValueError):
    """A policy folder or file is missing, incomplete or corrupt (the message names it)."""


@dataclass(frozen=True)
class Provenance:
    """Where a policy came from."""

    source: str
    """'best' (the run's best evaluation so far on all its training cameras) or 'checkpoint'
    (a learner checkpoint's policy)."""
    run_id: str
    policy_version: int
    env_steps: int
    """Learner env steps when these weights were current (the evaluation's step for 'best')."""
    updates: int | None = None
    path: str = ""
    """The file the weights were read from."""
    evaluation: Mapping[str, Any] | None = None
    """The evaluation that chose it ('best'): camera_set, episodes, success_rate,
    any_success_rate, mean_return, std_return, env_step."""
    commit: str = ""
    """The code's git commit at export time ('+dirty' with uncommitted changes)."""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["evaluation"] = None if self.evaluation is None else dict(self.evaluation)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Provenance:
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


def policy_spec(cfg: RunConfig, spec: ObsSpec) -> dict[str, Any]:
    """The "policy" section of config.json: what a user needs to feed the policy."""
    return {
        "task": cfg.env.task,
        "cameras": list(spec.cameras),
        "image_shape": list(spec.image_shape),
        "image_size": cfg.env.image_size,
        "frame_stack": spec.frame_stack,
        "action_dim": spec.action_dim,
        "action_range": [-1.0, 1.0],
        "action_repeat": cfg.env.action_repeat,
        "proprio_dim": spec.proprio_dim,
        "method": cfg.agent.method,
        "base": cfg.agent.base,
        "variant": cfg.agent.mvd.variant,
        "seed": cfg.seed,
    }


def spec_from_policy_section(p: Mapping[str, Any]) -> ObsSpec:
    shape = tuple(int(v) for v in p["image_shape"])
    if len(shape) != 3:
        raise ValueError(f"image_shape {shape} is not (C, H, W)")
    return ObsSpec(
        cameras=tuple(str(c) for c in p["cameras"]),
        image_shape=(shape[0], shape[1], shape[2]),
        action_dim=int(p["action_dim"]),
        proprio_dim=int(p.get("proprio_dim", 0)),
    )


# -- safetensors files -------------------------------------------------------------------------


def write_safetensors(
    path: Path, tensors: Mapping[str, Tensor], metadata: Mapping[str, str], dtype: Dtype
) -> None:
    """`tensors` cast to `dtype` (CPU, contiguous) into `path`, atomically (temporary file,
    fsync, rename)."""
    from safetensors.torch import save_file

    if dtype not in DTYPES:
        raise ValueError(f"dtype {dtype!r}: allowed one of {', '.join(DTYPES)}")
    out = {k: v.detach().to("cpu", DTYPES[dtype]).contiguous() for k, v in tensors.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        save_file(out, str(tmp), metadata={**metadata, "dtype": dtype})
        with tmp.open("rb+") as f:
            os.fsync(f.fileno())
        tmp.chmod(0o644)  # safetensors creates it 0600: others may read a policy
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_metadata(path: Path) -> dict[str, str]:
    """The header metadata of a safetensors file (the tensors are not read)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except Exception as e:  # safetensors raises its own error types for bad headers
        raise PolicyFileError(f"{path} is not a readable safetensors file ({e})") from e


def read_safetensors(path: Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    """(float32 tensors, header metadata) of a safetensors file."""
    from safetensors.torch import load_file

    meta = read_metadata(path)
    try:
        tensors = load_file(str(path))
    except Exception as e:
        raise PolicyFileError(f"{path} is not a readable safetensors file ({e})") from e
    return {k: v.to(torch.float32) for k, v in tensors.items()}, meta


# -- the best policy of a run --------------------------------------------------------------------


def write_best_policy(
    path: Path, tensors: Mapping[str, Tensor], cfg: RunConfig, provenance: Provenance
) -> None:
    """The best-so-far policy file: float32 tensors, the run config and the provenance in the
    header, so that it exports and evaluates on its own."""
    meta = {
        "format": BEST_FORMAT,
        "format_version": str(FORMAT_VERSION),
        "config": json.dumps(cfg.to_dict(), sort_keys=True),
        "provenance": json.dumps(provenance.to_dict(), sort_keys=True),
    }
    write_safetensors(path, tensors, meta, "float32")


def best_score(path: Path) -> tuple[float, float] | None:
    """(success_rate, mean_return) of a best-policy file's evaluation, read from its header;
    None if there is no such file or it cannot be read (it will be replaced)."""
    if not path.is_file():
        return None
    try:
        ev = json.loads(read_metadata(path)["provenance"])["evaluation"]
        return float(ev["success_rate"]), float(ev["mean_return"])
    except (PolicyFileError, KeyError, TypeError, ValueError):
        return None


def read_best_policy(path: Path) -> tuple[RunConfig, dict[str, Tensor], Provenance]:
    tensors, meta = read_safetensors(path)
    if meta.get("format") != BEST_FORMAT:
        raise PolicyFileError(f"{path}: not a best-policy file (format {meta.get('format')!r})")
    try:
        cfg = RunConfig.from_dict(json.loads(meta["config"]))
        prov = Provenance.from_dict(json.loads(meta["provenance"]))
    except (KeyError, ValueError, TypeError) as e:
        raise PolicyFileError(f"{path}: unreadable config or provenance ({e})") from e
    return cfg, tensors, replace_path(prov, path)


def replace_path(p: Provenance, path: Path) -> Provenance:
    d = p.to_dict()
    d["path"] = str(path)
    return Provenance.from_dict(d)


# -- exported folders ----------------------------------------------------------------------------


def is_policy_dir(path: Path) -> bool:
    return path.is_dir() and (path / CONFIG_FILE).is_file() and (path / POLICY_FILE).is_file()


def write_policy_dir(
    out: Path,
    tensors: Mapping[str, Tensor],
    cfg: RunConfig,
    spec: ObsSpec,
    provenance: Provenance,
    *,
    dtype: Dtype = "float32",
    eval_rows: Sequence[Mapping[str, str]] = (),
) -> Path:
    """Write policy.safetensors, config.json and README.md into `out` (created); `eval_rows`
    are the run's eval.csv rows for the model card. Returns `out`."""
    out.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION)}
    write_safetensors(out / POLICY_FILE, tensors, meta, dtype)
    config = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "dtype": dtype,
        "policy": policy_spec(cfg, spec),
        "provenance": provenance.to_dict(),
        "run_config": cfg.to_dict(),
    }
    (out / CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    (out / CARD_FILE).write_text(model_card(cfg, spec, provenance, eval_rows, dtype=dtype))
    return out


@dataclass(frozen=True)
class PolicyDir:
    """An exported policy folder, read."""

    cfg: RunConfig
    spec: ObsSpec
    tensors: dict[str, Tensor]
    """float32, whatever the stored dtype."""
    provenance: Provenance
    dtype: str
    path: Path


def read_policy_dir(path: Path) -> PolicyDir:
    """Read an exported policy folder; PolicyFileError saying what is wrong otherwise."""
    path = Path(path)
    if not path.is_dir():
        raise PolicyFileError(f"{path} is not a folder (an exported policy is a folder)")
    for name in (CONFIG_FILE, POLICY_FILE):
        if not (path / name).is_file():
            raise PolicyFileError(
                f"{path} is not an exported policy: {name} is missing (`mvd-cluster export` "
                f"writes {POLICY_FILE}, {CONFIG_FILE} and {CARD_FILE})"
            )
    try:
        config = json.loads((path / CONFIG_FILE).read_text())
    except (OSError, ValueError) as e:
        raise PolicyFileError(f"{path / CONFIG_FILE} is not readable JSON ({e})") from e
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise PolicyFileError(
            f"{path / CONFIG_FILE}: not an mvd policy config (no format {FORMAT!r})"
        )
    if int(config.get("format_version", 0)) > FORMAT_VERSION:
        raise PolicyFileError(
            f"{path}: format version {config.get('format_version')} is newer than this code's "
            f"{FORMAT_VERSION}"
        )
    try:
        cfg = RunConfig.from_dict(config["run_config"])
        spec = spec_from_policy_section(config["policy"])
        prov = Provenance.from_dict(config.get("provenance", {}))
    except (KeyError, TypeError, ValueError, ConfigError) as e:
        raise PolicyFileError(f"{path / CONFIG_FILE}: incomplete or invalid ({e})") from e
    tensors, meta = read_safetensors(path / POLICY_FILE)
    if meta.get("format") != FORMAT:
        raise PolicyFileError(f"{path / POLICY_FILE}: not an mvd policy file")
    return PolicyDir(cfg, spec, tensors, prov, str(meta.get("dtype", "float32")), path)


def policy_from(
    cfg: RunConfig,
    spec: ObsSpec,
    tensors: Mapping[str, Tensor],
    *,
    where: Path | str,
    seed: int | None = None,
    device: str | torch.device = "cpu",
) -> Policy:
    """A `Policy` of `cfg`'s agent holding `tensors`; PolicyFileError if they do not fit."""
    policy = Policy(cfg.agent, spec, seed=cfg.seed if seed is None else seed, device=device)
    try:
        policy.load_tensors(tensors)
    except ValueError as e:
        raise PolicyFileError(f"{where}: the weights do not match the config ({e})") from None
    return policy


def load(
    path: Path | str, *, seed: int | None = None, device: str | torch.device = "cpu"
) -> Policy:
    """The policy of an exported folder (`mvd-cluster export`, or `save`), float32, its acting
    generator seeded with the run seed (or `seed`); no Zenoh, no learner. PolicyFileError says
    what is wrong with a folder that is not one."""
    d = read_policy_dir(Path(path))
    return policy_from(d.cfg, d.spec, d.tensors, where=d.path, seed=seed, device=device)


def save(
    policy: Policy, folder: Path | str, run_config: RunConfig, *, dtype: Dtype = "float32"
) -> Path:
    """Write `policy` as an exported folder (`load` reads it back); `run_config` is its run's
    config (the task, for offline evaluation). `mvd-cluster export` also puts the run's
    evaluations and provenance into the model card."""
    prov = Provenance(source="policy", run_id=run_config.run_id, policy_version=0, env_steps=0)
    return write_policy_dir(
        Path(folder), policy.tensors(), run_config, policy.spec, prov, dtype=dtype
    )


# -- the model card -------------------------------------------------------------------------------


def code_commit() -> str:
    """The git commit of this code ('+dirty' with uncommitted tracked changes); '' outside a
    git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return head + ("+dirty" if dirty else "")


def _num(row: Mapping[str, str], key: str) -> float:
    try:
        return float(row.get(key, "nan") or "nan")
    except ValueError:
        return math.nan


def eval_table(rows: Sequence[Mapping[str, str]], env_step: int) -> tuple[int | None, list[str]]:
    """Markdown rows of the evaluations (no failing cameras) at the newest evaluated env step
    <= `env_step`, one per camera set (the newest row of each); (that step, lines)."""
    clean = [r for r in rows if not r.get("fail_schedule") and _num(r, "env_step") <= env_step]
    if not clean:
        return None, []
    at = int(max(_num(r, "env_step") for r in clean))
    last: dict[str, Mapping[str, str]] = {}
    for r in clean:
        if int(_num(r, "env_step")) == at:
            last[r.get("camera_set", "?")] = r
    lines = [
        "| camera set | episodes | success (final step) | success (any step) | return | "
        "policy version |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in sorted(last.items(), key=lambda kv: (kv[0] != "all", kv[0])):
        lines.append(
            f"| {name} | {r.get('episodes', '')} | {_num(r, 'success_rate'):.2f} | "
            f"{_num(r, 'any_success_rate'):.2f} | {_num(r, 'mean_return'):.2f} ± "
            f"{_num(r, 'std_return'):.2f} | {r.get('policy_version', '')} |"
        )
    return at, lines


def model_card(
    cfg: RunConfig,
    spec: ObsSpec,
    prov: Provenance,
    eval_rows: Sequence[Mapping[str, str]],
    *,
    dtype: str,
) -> str:
    cams = ", ".join(f"`{c}`" for c in train_cameras(cfg))
    chosen = {
        "best": "the run's best evaluation so far on the cameras it trained on, together "
        "(final-step success, then return)",
        "checkpoint": "a learner checkpoint's policy",
        "policy": "a policy written with `mvd.export.save`",
    }.get(prov.source, prov.source)
    steps = f"{prov.env_steps:,} env steps" + (
        f", {prov.updates:,} updates" if prov.updates is not None else ""
    )
    proprio = (
        f"`proprio=` float32 ({spec.proprio_dim},) (hand xyz + gripper opening)"
        if spec.proprio_dim
        else "no proprio"
    )
    lines = [
        f"# {cfg.run_id}: {cfg.agent.base} + {cfg.agent.method} on {cfg.env.task}",
        "",
        f"- Task: `{cfg.env.task}`; cameras {cams} ({cfg.env.image_size} px, frame stack "
        f"{cfg.env.frame_stack}, action repeat {cfg.env.action_repeat}).",
        f"- Method: {cfg.agent.base} + {cfg.agent.method}"
        + (f" ({cfg.agent.mvd.variant} variant)" if cfg.agent.method.startswith("mvd") else "")
        + f", seed {cfg.seed}.",
        f"- Training: {steps} (policy version {prov.policy_version}) of a {cfg.total_steps:,}"
        "-step budget.",
        f"- Chosen as: {chosen}.",
        f"- Weights: encoders + actor, {dtype}, `{POLICY_FILE}` (safetensors).",
        f"- Exported {time.strftime('%Y-%m-%d %H:%M:%S %Z')} by commit "
        f"`{prov.commit or 'unknown'}`.",
        "",
        "## Use",
        "",
        "```python",
        "from mvd import export",
        "",
        'policy = export.load("this/folder")',
        "action = policy.act(frames, deterministic=True)"
        f"  # float32 ({spec.action_dim},) in [-1, 1]",
        "```",
        "",
        f"`frames`: camera name -> uint8 array {tuple(spec.image_shape)} (RGB, channels first, "
        f"{spec.frame_stack} frame(s) stacked oldest first), for any non-empty subset of the "
        f"cameras; {proprio}. With several cameras the shared and private parts are drawn from "
        "them afresh on every call (the paper's act-time rule), from a generator seeded with "
        "the run seed. `mvd-cluster serve this/folder` serves it over Zenoh; "
        "`mvd-cluster evaluate --checkpoint this/folder` evaluates it.",
        "",
        "## Evaluation",
        "",
    ]
    if prov.evaluation:
        e = prov.evaluation
        lines += [
            f"Chosen by the evaluation of camera set `{e.get('camera_set')}` at env step "
            f"{int(e.get('env_step', prov.env_steps)):,}: success {float(e['success_rate']):.2f}, "
            f"return {float(e['mean_return']):.2f} over {e.get('episodes')} episodes.",
            "",
        ]
    at, table = eval_table(eval_rows, prov.env_steps)
    if at is None:
        lines.append("No evaluation of these weights in the run's eval.csv.")
    else:
        lines += [
            f"From the run's eval.csv at env step {at:,} (deterministic episodes, no camera "
            "failing; each camera set's evaluator took the newest weights it held):",
            "",
            *table,
        ]
    return "\n".join(lines) + "\n"


__all__ = [
    "BEST_POLICY_FILE",
    "CARD_FILE",
    "CONFIG_FILE",
    "DTYPES",
    "POLICY_FILE",
    "PolicyDir",
    "PolicyFileError",
    "Provenance",
    "best_score",
    "code_commit",
    "is_policy_dir",
    "load",
    "model_card",
    "policy_from",
    "read_best_policy",
    "read_policy_dir",
    "save",
    "write_best_policy",
    "write_policy_dir",
]
