"""Save and reload whole in-library policies between harness runs (safetensors + JSON, no pickle)."""

from __future__ import annotations

import json
from pathlib import Path

import safetensors.torch

from sdp import artifacts as A
from sdp.baselines import TCDPolicy
from sdp.config import ModelConfig, TaskSpec
from sdp.normalizer import Normalizer
from sdp.policy import SparseDiffusionPolicy


def save(policy: SparseDiffusionPolicy, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"kind": "tcd" if isinstance(policy, TCDPolicy) else "sdp", "model_config": policy.cfg.to_dict()}
    meta["tasks"] = [s.to_dict() for s in policy.tasks.values()]
    if meta["kind"] == "tcd":
        safetensors.torch.save_file(
            {k: v.contiguous() for k, v in policy.state_dict().items()}, folder / "state.safetensors"
        )
    else:
        arts = [A.export_trunk(policy), *A.export_experts(policy)]
        for t in policy.tasks:
            arts += A.export_task(policy, t).all()
        meta["artifacts"] = []
        for a in arts:
            (folder / f"{a.sha256}.safetensors").write_bytes(a.data)
            meta["artifacts"].append({"kind": a.kind, "sha256": a.sha256, "meta": a.meta})
    (folder / "policy.json").write_text(json.dumps(meta, indent=1))


def load(folder: Path) -> SparseDiffusionPolicy:
    meta = json.loads((folder / "policy.json").read_text())
    cfg = ModelConfig.from_dict(meta["model_config"])
    specs = [TaskSpec.from_dict(t) for t in meta["tasks"]]
    if meta["kind"] == "tcd":
        pol = TCDPolicy(cfg)
        for s in specs:
            pol.register_task(s, Normalizer(s.obs_dim, s.action_dim))
        pol.load_state_dict(safetensors.torch.load_file(folder / "state.safetensors"))
        return pol.eval()
    arts = [
        A.Artifact(m["kind"], (folder / f"{m['sha256']}.safetensors").read_bytes(), m["meta"], m["sha256"])
        for m in meta["artifacts"]
    ]
    by_task: dict[str, dict[str, A.Artifact]] = {}
    for a in arts:
        if a.kind in ("router", "obs_encoder", "normalizer"):
            by_task.setdefault(a.meta["task"], {})[a.kind] = a
    tasks = [A.TaskArtifacts(s, **by_task[s.name]) for s in specs]  # type: ignore[arg-type]
    trunk = next(a for a in arts if a.kind == "trunk")
    return A.build_policy(cfg, trunk, [a for a in arts if a.kind == "expert"], tasks)


def from_bundles(paths: list[Path]) -> SparseDiffusionPolicy:
    """One policy holding every task of the given bundles (`sdp export`), e.g. a registry's library.

    The bundles must come from one registry: the same model config and trunk; each brings the
    experts its task can select, and the union is the library's."""
    from sdp.bundle import read_bundle

    contents = [read_bundle(p) for p in paths]
    first = contents[0]
    if any(c.trunk.sha256 != first.trunk.sha256 for c in contents):
        raise ValueError("the bundles hold different trunks: they are not from one registry")
    experts = {e.sha256: e for c in contents for e in c.experts}
    return A.build_policy(first.model_config, first.trunk, list(experts.values()), [c.task for c in contents])


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(
        description="Save the policy of several task bundles as one snapshot folder."
    )
    ap.add_argument(
        "bundles", nargs="+", type=Path, help="bundles from `sdp export TASK --out FILE`, in task order"
    )
    ap.add_argument("--out", type=Path, required=True, help="snapshot folder to write")
    a = ap.parse_args()
    pol = from_bundles(a.bundles)
    save(pol, a.out)
    print(f"wrote {a.out}: tasks {list(pol.tasks)}")
