"""The pipeline's closed-loop reuse rule: a results file is taken again only when it was driven exactly so."""

from __future__ import annotations

import json

from moedrive.pipeline import stages


def _results(route_ids, fingerprint):
    records = [{"route_id": f"RouteScenario_{i}_rep0"} for i in route_ids]
    return {
        "_checkpoint": {"records": records, "progress": [len(records), len(records)]},
        "study": fingerprint,
    }


def test_a_results_file_is_reused_only_for_the_same_checkpoint_tau_and_routes(tmp_path):
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(b"weights")
    routes = [{"route_id": 1, "seed": 1}, {"route_id": 2, "seed": 2}]
    task = {"kind": "planner", "ckpt": str(ckpt), "tau": 0.0, "routes": routes}
    fingerprint = stages.fingerprint(task)
    path = tmp_path / "r.json"
    path.write_text(json.dumps(_results([1, 2], fingerprint)))
    assert stages.reusable(path, fingerprint) is not None
    assert stages.reusable(path, {**fingerprint, "tau": 0.25}) is None
    assert (
        stages.reusable(path, stages.fingerprint({**task, "batch": 10})) is None
    )  # lock-step batches round differently
    other_seeds = stages.fingerprint({**task, "routes": [{**r, "seed": r["seed"] + 5} for r in routes]})
    assert stages.reusable(path, other_seeds) is None  # same route ids, other --data-seed
    path.write_text(json.dumps(_results([2, 1], fingerprint)))  # other order: not the chunk asked for
    assert stages.reusable(path, fingerprint) is None
    partial = _results([1], fingerprint)
    partial["_checkpoint"]["progress"] = [1, 2]
    path.write_text(json.dumps(partial))
    assert stages.reusable(path, fingerprint) is None
    path.write_text(json.dumps(_results([1, 2], fingerprint)))
    ckpt.write_bytes(b"retrained weights")  # a retrained checkpoint must be driven again
    assert stages.reusable(path, stages.fingerprint(task)) is None
    path.write_text("{not json")
    assert stages.reusable(path, fingerprint) is None
