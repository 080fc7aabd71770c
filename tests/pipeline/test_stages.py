"""The pipeline's closed-loop reuse rule: a results file is taken again only when it was driven exactly so."""

from __future__ import annotations

import json

from moedrive.pipeline import stages
from moedrive.runs import dumps_strict
from moedrive.testing import FollowTarget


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


def _task(label, n_routes, batch=10, kind="planner", first=0):
    routes = [{"sim_type": "SimSpeedLimit", "seed": i, "route_id": i} for i in range(first, first + n_routes)]
    return {
        "key": label,
        "kind": kind,
        "ckpt": f"{label}.ckpt",
        "tau": None,
        "batch": batch,
        "routes": routes,
    }


def test_a_models_small_tasks_share_one_lockstep_batch_and_nothing_else_does():
    one_route = [_task("a", 1, first=i) for i in range(12)]  # twelve one-route types of one model
    jobs = stages.pack(one_route)
    assert [len(j["parts"]) for j in jobs] == [10, 2]  # up to a batch of routes per job, in order
    assert [p["routes"][0]["route_id"] for j in jobs for p in j["parts"]] == list(range(12))
    assert [len(j["parts"]) for j in stages.pack([_task("a", 10), _task("a", 10)])] == [1, 1]  # full batches
    assert [len(j["parts"]) for j in stages.pack([_task("a", 4), _task("b", 4)])] == [1, 1]  # other model
    assert [len(j["parts"]) for j in stages.pack([_task("a", 1, batch=1)] * 3)] == [1, 1, 1]  # no lock-step
    other_tau = {**_task("a", 1), "tau": 0.25}
    assert [len(j["parts"]) for j in stages.pack([_task("a", 1), other_tau])] == [1, 1]


def test_a_packed_job_writes_each_task_the_file_it_would_have_alone(tmp_path, monkeypatch):
    import moedrive.sim.policies as policies

    monkeypatch.setattr(
        policies,
        "policy_factory",
        lambda kind, ckpt=None, tau=None, force_expert=None, runtime=None: FollowTarget,
    )
    types = ["SimSpeedLimit", "SimStaticObstacle", "SimCutIn"]

    def tasks(folder):
        return [
            {
                "key": ("follow", t),
                "kind": "planner",
                "batch": 4,
                "fingerprint": {"type": t},
                "routes": [{"sim_type": t, "seed": i, "route_id": 10 * i + k} for k in range(1 + (i == 1))],
                "out_json": str(tmp_path / folder / f"{t}.json"),
            }  # fmt: skip
            for i, t in enumerate(types)
        ]

    packed = stages.pack(tasks("packed"))
    assert len(packed) == 1 and len(packed[0]["parts"]) == 3  # 1 + 2 + 1 routes in one batch of 4
    outs = stages.drive_task(packed[0])
    alone = [out for task in tasks("alone") for out in stages.drive_task({"parts": [task]})]

    def comparable(data):
        records = [
            {**r, "meta": {k: v for k, v in r["meta"].items() if k not in ("duration_system", "timings_s")}}
            for r in data["_checkpoint"]["records"]
        ]
        return {**data, "_checkpoint": {**data["_checkpoint"], "records": records}, "study_wall_s": None}

    assert [o["key"] for o in outs] == [o["key"] for o in alone]
    assert [comparable(o["data"]) for o in outs] == [comparable(o["data"]) for o in alone]
    assert [len(o["data"]["_checkpoint"]["records"]) for o in outs] == [1, 2, 1]
    assert [r["index"] for r in outs[1]["data"]["_checkpoint"]["records"]] == [0, 1]
    for t, out in zip(types, outs):  # each task's file is its own results
        assert json.loads((tmp_path / "packed" / f"{t}.json").read_text()) == json.loads(
            dumps_strict(out["data"])
        )
        assert out["data"]["study"] == {"type": t}
    statuses = {r["status"] for o in outs for r in o["data"]["_checkpoint"]["records"]}
    assert len(statuses) > 1, statuses  # the routes end differently: the comparison compares something


def test_a_packed_job_is_reused_whole_or_driven_whole(tmp_path, monkeypatch):
    import moedrive.pipeline.pool as pool
    import moedrive.sim.policies as policies

    driven: list[list] = []

    def in_process(fn, jobs, workers):
        for job in jobs:
            driven.append([part["key"] for part in job["parts"]])
            yield fn(job)

    monkeypatch.setattr(
        policies,
        "policy_factory",
        lambda kind, ckpt=None, tau=None, force_expert=None, runtime=None: FollowTarget,
    )
    monkeypatch.setattr(pool, "imap_spawned", in_process)
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(b"weights")
    types = ["SimSpeedLimit", "SimStaticObstacle", "SimCutIn"]

    def tasks():
        return [
            {
                "key": t,
                "kind": "planner",
                "ckpt": str(ckpt),
                "batch": 4,
                "routes": [{"sim_type": t, "seed": i, "route_id": i}],
                "out_json": str(tmp_path / f"{t}.json"),
            }  # fmt: skip
            for i, t in enumerate(types)
        ]

    first = stages.drive(tasks(), workers=1)
    assert driven == [types]  # one job of three one-route tasks
    fingerprint = json.loads((tmp_path / "SimCutIn.json").read_text())["study"]
    assert fingerprint["job_routes"] == [0, 1, 2]  # the routes it was driven beside
    again = stages.drive(tasks(), workers=1)
    assert driven == [types]  # every part complete: nothing driven
    assert {k: json.loads(dumps_strict(v)) for k, v in first.items()} == again  # the files' results
    (tmp_path / "SimStaticObstacle.json").unlink()
    stages.drive(tasks(), workers=1)
    assert driven == [types, types]  # one part missing: the whole job again, as a fresh run would drive it
