"""Routes driven in lock-step (one batched policy call per step) give the records of routes driven one by one."""

from __future__ import annotations

import numpy as np

from moedrive.inference import BatchPlan
from moedrive.sim.closed_loop import drive_lockstep, evaluate_suite
from moedrive.sim.policies import PlannerPolicy
from moedrive.sim.scenarios import RouteSpec
from moedrive.testing import FollowTarget as Follow

ROUTES = [
    RouteSpec("SimSpeedLimit", seed=0, route_id=0),
    RouteSpec("SimStaticObstacle", seed=1, route_id=1),
    RouteSpec("SimCutIn", seed=2, route_id=2),
    RouteSpec("SimTrafficLight", seed=3, route_id=3),
    RouteSpec("SimSpeedLimit", seed=4, route_id=4),
]


def comparable(record: dict) -> dict:
    meta = {k: v for k, v in record["meta"].items() if k not in ("duration_system", "timings_s")}
    return {**{k: v for k, v in record.items() if k != "meta"}, "meta": meta}


def test_lockstep_records_equal_one_by_one_records_and_every_call_is_padded():
    one_by_one = evaluate_suite(Follow, ROUTES, progress=False)["_checkpoint"]["records"]
    policy = Follow()
    lockstep = evaluate_suite(lambda: policy, ROUTES, progress=False, batch=3)["_checkpoint"]["records"]
    assert [comparable(r) for r in lockstep] == [comparable(r) for r in one_by_one]
    assert [r["index"] for r in lockstep] == [0, 1, 2, 3, 4]
    assert {pad for _, pad in policy.calls} == {3}
    sizes = [n for n, _ in policy.calls]
    assert max(sizes) == 3 and min(sizes) >= 1  # three routes at once, fewer only at the tail
    steps = sum(r["meta"]["steps"] for r in one_by_one)
    assert len(policy.calls) < steps / 2  # batched: far fewer policy calls than frames
    statuses = {r["status"] for r in one_by_one}
    assert len(statuses) > 1, statuses  # the routes end differently (the test compares real differences)


def test_a_frame_that_raises_crashes_its_route_only():
    class Flaky(Follow):
        """Raises for every frame of the first route it sees, from step 3 on."""

        def __init__(self):
            super().__init__()
            self.first_world = None

        def act(self, obs):
            self.first_world = self.first_world or obs.world
            if obs.world is self.first_world and obs.step >= 3:
                raise RuntimeError("boom")
            return super().act(obs)

        def act_batch(self, observations, pad_to=None):
            return [self.act(o) for o in observations]

    class WithWorld(Flaky):
        needs_image = False

    records = drive_lockstep(ROUTES[:3], WithWorld(), batch=3)
    reference = evaluate_suite(Follow, ROUTES[:3], progress=False)["_checkpoint"]["records"]
    assert records[0]["status"] == "Failed - Agent crashed" and records[0]["meta"]["steps"] == 3
    assert "boom" in records[0]["meta"]["agent_error"]
    assert [comparable(r) for r in records[1:]] == [comparable(r) for r in reference[1:]]


class BatchFakePlanner:
    """Stands in for moedrive.inference.Planner's batched call; records the batch shapes it was given."""

    image_size = (32, 64)
    camera_crop = None
    expert_names = ["global", "merging"]

    def __init__(self):
        self.shapes: list[tuple[int, ...]] = []

    def plan_batch(self, images, speeds, target_points, commands, all_experts=False):
        self.shapes.append(images.shape)
        direction = target_points / np.maximum(np.linalg.norm(target_points, axis=1, keepdims=True), 1e-6)
        waypoints = np.arange(1, 5)[None, :, None] * 3.0 * direction[:, None, :]
        n = len(images)
        return BatchPlan(
            waypoints=waypoints,
            expert_index=np.zeros(n, dtype=np.int64),
            expert_names=self.expert_names,
            uncertainty=np.full(n, 0.2),
        )


def test_planner_policy_batches_the_prepared_frames_padded_to_the_batch():
    planner = BatchFakePlanner()
    records = drive_lockstep(ROUTES[:2], PlannerPolicy(planner), batch=4)
    assert set(planner.shapes) == {(4, 32, 64, 3)}  # two routes, padded to four frames
    assert all(r["meta"]["expert_usage"] == {"global": 1.0} for r in records)
    assert records[0]["scores"]["score_route"] > 50.0
