"""The robot client's rules, deterministically: a fake clock, a fake robot implementing LeRobot's
`Robot` interface, and a fake policy worker that answers after a set number of ticks (the real
worker against a served model is tested from crates/serve/tests/server.rs via robot_check.py)."""

import ast
import importlib.util
import sys
import unittest
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gaussvla_robot import robot_api  # noqa: E402
from gaussvla_robot.chunking import ChunkSchedule  # noqa: E402
from gaussvla_robot.fake import FakeRobot, FakeRobotConfig  # noqa: E402
from gaussvla_robot.loop import ControlLoop  # noqa: E402
from gaussvla_robot.observation import MappingError, ObservationMapper  # noqa: E402
from gaussvla_robot.safety import SafetyLimits, UnsafeAction, limits_from_robot, max_step_from_robot  # noqa: E402

JOINTS = ["j0.pos", "j1.pos", "j2.pos"]
METADATA = {
    "action_horizon": 8,
    "action_dim": 3,
    "observation_keys": {
        "observation.images.top": {"dtype": "|u1", "shape": [-1, -1, 3], "required": True},
        "observation.images.top_depth": {"dtype": "<f4", "shape": [-1, -1], "required": True},
        "observation.images.side": {"dtype": "|u1", "shape": [-1, -1, 3], "required": True},
        "prompt": {"dtype": "str", "shape": [], "required": True},
    },
}


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


class TickWorker:
    """Answers each request `delay` ticks later with `make(request_number)`: an (H, 3) chunk, a
    string (a server error), or None (never answers)."""

    def __init__(self, make, delay=1, rate_hz=10.0, clock=None):
        self.make, self.delay, self.rate, self.clock = make, delay, rate_hz, clock
        self.in_flight = False
        self.pending = None
        self.requests = []
        self.errors = self.disconnects = self.abandoned = 0

    def request(self, obs, step):
        self.in_flight = True
        self.requests.append(obs)
        self.pending = (step, self.delay, len(self.requests) - 1)

    def poll(self):
        if self.pending is None:
            return None
        step, left, n = self.pending
        if left > 0:
            self.pending = (step, left - 1, n)
            return None
        reply = self.make(n)
        if reply is None:
            return None
        self.pending = None
        self.in_flight = False
        if isinstance(reply, str):
            return ("error", step, reply)
        return (np.asarray(reply, dtype=np.float64), step, self.delay / self.rate)

    def abandon(self):
        self.abandoned += 1
        self.pending = None
        self.in_flight = False


def make_loop(make, mode="sync", execute=4, delay=1, max_step=200.0, rate=10.0, stale=2.0, dry_run=False,
              robot=None, blend=True):
    clock = Clock()
    robot = robot or FakeRobot(FakeRobotConfig())
    robot.connect()
    worker = TickWorker(make, delay, rate, clock)
    mapper = ObservationMapper(METADATA, robot, "stack the cubes", JOINTS)
    limits = SafetyLimits.build(JOINTS, {j: (-100, 100) for j in JOINTS}, max_step)
    schedule = ChunkSchedule(mode, execute, METADATA["action_horizon"], blend=blend)
    loop = ControlLoop(robot, worker, mapper, limits, schedule, rate, stale, dry_run=dry_run, clock=clock,
                       sleep=clock.sleep)
    return loop, robot, worker


def constant_chunks(n):
    """Chunk n: every action is (10n + i) for its index i."""
    return np.array([[10.0 * n + i] * 3 for i in range(8)])


class SafetyTest(unittest.TestCase):
    def test_limits_and_steps_are_clipped_and_counted(self):
        s = SafetyLimits.build(JOINTS, {"j0.pos": (-1, 1), "j1.pos": (0, 10), "j2.pos": (-5, 5)}, {"j0.pos": 0.5, "j1.pos": 2, "j2.pos": 1})
        out = s.apply(np.array([3.0, 5.0, -9.0]), last=np.array([0.0, 4.0, 0.0]))
        np.testing.assert_allclose(out, [0.5, 5.0, -1.0])
        self.assertEqual(s.stats(), {"clipped_limit": 1, "clipped_step": 1, "clipped_lead": 0, "refused": 0})
        np.testing.assert_allclose(s.apply(np.array([0.2, 3.0, 0.0]), last=np.array([0.0, 4.0, 0.0])), [0.2, 3.0, 0.0])
        with self.assertRaises(UnsafeAction):
            s.apply(np.array([np.nan, 0, 0]), last=None)
        with self.assertRaises(UnsafeAction):
            s.apply(np.array([0.0, 0.0]), last=None)
        self.assertEqual(s.refused, 2)
        with self.assertRaisesRegex(ValueError, "no joint limits for"):
            SafetyLimits.build(JOINTS, {"j0.pos": (0, 1)}, 1.0)
        with self.assertRaisesRegex(ValueError, "lower < upper"):
            SafetyLimits.build(["a"], {"a": (1, 1)}, 1.0)
        with self.assertRaisesRegex(ValueError, "positive"):
            SafetyLimits.build(["a"], {"a": (0, 1)}, 0.0)

    def test_limits_come_from_the_robot(self):
        robot = FakeRobot(FakeRobotConfig(joint_limits={j: (-7, 7) for j in JOINTS}, max_relative_target=2.5))
        self.assertEqual(limits_from_robot(robot)["j1.pos"], (-7, 7))
        self.assertEqual(max_step_from_robot(robot), 2.5)

        class Motor:
            def __init__(self, mode):
                self.norm_mode = mode

        class Bus:
            motors = {"shoulder_pan": Motor("MotorNormMode.RANGE_M100_100"), "gripper": Motor("MotorNormMode.RANGE_0_100"),
                      "wrist_roll": Motor("MotorNormMode.DEGREES")}

        class So101Like:
            bus = Bus()

            class config:
                max_relative_target = {"gripper": 3.0}

        limits = limits_from_robot(So101Like())
        self.assertEqual(limits, {"shoulder_pan.pos": (-100.0, 100.0), "gripper.pos": (0.0, 100.0), "wrist_roll.pos": (-180.0, 180.0)})
        self.assertEqual(max_step_from_robot(So101Like()), {"gripper.pos": 3.0})
        # Calibrated, a degrees-mode joint gets its calibrated range (as LeRobot normalises it:
        # (raw − mid)·360/4095 for the STS3215's 4096 steps), not ±180.
        from types import SimpleNamespace

        Motor.model = "sts3215"
        Bus.calibration = {"wrist_roll": SimpleNamespace(range_min=1000, range_max=3048)}
        Bus.model_resolution_table = {"sts3215": 4096}
        lo, hi = limits_from_robot(So101Like())["wrist_roll.pos"]
        self.assertAlmostEqual(hi, 1024 * 360 / 4095)
        self.assertAlmostEqual(lo, -hi)


class ChunkingTest(unittest.TestCase):
    def test_sync_executes_k_of_each_chunk_then_waits(self):
        loop, robot, worker = make_loop(constant_chunks, mode="sync", execute=4, delay=1)
        loop.run(steps=14)
        sent = robot.commands()[:, 0].tolist()
        # Tick 0 asks and holds; the chunk is in at tick 2 (1 tick of latency), 4 actions run,
        # then the arm holds while the next chunk is computed.
        self.assertEqual(sent, [0, 0, 0, 1, 2, 3, 3, 3, 10, 11, 12, 13, 13, 13])
        self.assertEqual(len(worker.requests), 3)
        self.assertEqual(loop.stats["executed"], 8)
        self.assertEqual(loop.stats["held_waiting"], 6)
        # Every request carries what the server's metadata asks for.
        req = worker.requests[0]
        self.assertEqual(set(req), set(METADATA["observation_keys"]))
        self.assertEqual(req["prompt"], "stack the cubes")
        self.assertEqual(req["observation.images.top"].shape, (64, 64, 3))
        self.assertEqual(req["observation.images.top_depth"].dtype, np.uint16)

    def test_async_blends_the_overlap_linearly(self):
        # Chunk 0: all 0; chunk 1: all 40 (at its first index, 41 …). Request when 4 are left.
        chunks = [np.zeros((8, 3)), np.array([[40.0 + i] * 3 for i in range(8)])]
        loop, robot, worker = make_loop(lambda n: chunks[min(n, 1)], mode="async", execute=4, delay=2)
        loop.run(steps=12)
        sent = robot.commands()[:, 0]
        # Ticks 0–2 hold while chunk 0 is computed (asked at 0, in at 3: its first 3 actions are
        # past). With 4 of it left at tick 4 the next is asked; it is in at tick 7, 3 steps late,
        # so its actions 43.. overlap the one left of chunk 0: 0.5·0 + 0.5·43, then 44, 45.
        np.testing.assert_allclose(sent[:10], [0] * 7 + [21.5, 44, 45])
        s = ChunkSchedule("async", 4, 8)
        s.receive(np.zeros((8, 3)), 0)
        for _ in range(5):
            s.next_action()
        self.assertEqual(len(s.queue), 3)
        s.receive(np.array([[40.0 + i] * 3 for i in range(8)]), 2)
        blended = [a[0] for a in s.queue]
        # Overlap of 3: weights 1/4, 2/4, 3/4 toward actions 42, 43, 44; then 45.. as they are.
        np.testing.assert_allclose(blended, [0.25 * 42, 0.5 * 43, 0.75 * 44, 45, 46, 47])
        self.assertEqual(s.blended, 3)
        s2 = ChunkSchedule("async", 4, 8, blend=False)
        s2.receive(np.zeros((8, 3)), 0)
        s2.receive(np.full((8, 3), 5.0), 1)
        self.assertEqual([a[0] for a in s2.queue], [5.0] * 7)
        # A chunk all in the past is dropped.
        self.assertFalse(s2.receive(np.zeros((8, 3)), 8))
        self.assertEqual(s2.stale_dropped, 1)
        with self.assertRaises(ValueError):
            ChunkSchedule("async", 9, 8)

    def test_a_jumping_chunk_moves_the_arm_at_most_max_step_per_tick(self):
        loop, robot, _ = make_loop(lambda n: np.full((8, 3), 90.0 if n % 2 == 0 else -90.0), mode="async",
                                   execute=4, delay=1, max_step=5.0)
        loop.run(steps=60)
        cmds = robot.commands()
        self.assertTrue((np.abs(np.diff(cmds, axis=0)) <= 5.0 + 1e-9).all())
        self.assertLessEqual(np.abs(cmds[0]).max(), 5.0)  # the first command too, from the start pose
        self.assertGreater(loop.limits.clipped_step, 10)


class FaultTest(unittest.TestCase):
    def test_a_silent_server_makes_the_arm_hold_and_the_request_is_abandoned(self):
        answered = []

        def make(n):
            if n == 0:
                answered.append(n)
                return constant_chunks(5)
            return None  # never again

        loop, robot, worker = make_loop(make, mode="async", execute=4, delay=1, rate=10.0, stale=0.5)
        loop.run(steps=40)
        cmds = robot.commands()[:, 0]
        # The first chunk runs until its observation is 0.5 s old (the rest of it is dropped as
        # stale), then nothing newer comes: the arm holds where it is.
        self.assertEqual(cmds[-1], cmds[-20])
        self.assertGreaterEqual(worker.abandoned, 1)
        self.assertGreaterEqual(loop.stats["abandoned_requests"], 1)
        self.assertGreater(loop.stats["held_waiting"] + loop.stats["held_stale"], 20)
        self.assertGreaterEqual(loop.stats["held_stale"], 1)
        # Holding repeats a latched target (the last command): no jump.
        self.assertTrue((np.abs(np.diff(cmds)) <= 200).all())

    def test_server_errors_and_nonfinite_chunks_hold_and_are_counted(self):
        replies = ["bad request: refused", np.full((8, 3), np.nan), constant_chunks(2), "refused: the policy produced a non-finite action"]
        loop, robot, _ = make_loop(lambda n: replies[n % 4], mode="sync", execute=4, delay=0)
        loop.run(steps=24)
        s = loop.summary()
        self.assertGreaterEqual(s["server_errors"], 2)
        self.assertGreaterEqual(s["nonfinite_chunks"], 1)
        self.assertGreater(s["held_error"], 0)
        self.assertEqual(s["held"], s["held_waiting"] + s["held_error"] + s["held_stale"])
        sent = robot.commands()
        self.assertTrue(np.isfinite(sent).all())
        # Only chunk 2's actions (20 …) were executed, never anything of the refused ones.
        self.assertTrue(set(np.unique(sent[:, 0])) <= {0.0, 20.0, 21.0, 22.0, 23.0})

    def test_ctrl_c_holds_the_arm(self):
        robot = FakeRobot(FakeRobotConfig())
        calls = {"n": 0}
        real = robot.get_observation

        def observe():
            calls["n"] += 1
            if calls["n"] == 7:
                raise KeyboardInterrupt
            return real()

        robot.get_observation = observe
        loop, robot, _ = make_loop(constant_chunks, mode="sync", execute=4, delay=0, robot=robot)
        s = loop.run(steps=100)
        self.assertTrue(s["interrupted"])
        cmds = robot.commands()
        # The last command is the hold: the position the arm had reached.
        np.testing.assert_allclose(cmds[-1], cmds[-2])
        self.assertLess(len(cmds), 10)

    def test_dry_run_moves_nothing(self):
        loop, robot, worker = make_loop(constant_chunks, dry_run=True)
        loop.run(steps=10)
        self.assertEqual(robot.sent, [])
        self.assertGreater(loop.stats["executed"], 0)
        self.assertGreater(len(worker.requests), 0)

    def test_the_stale_timeout_must_exceed_a_chunk(self):
        with self.assertRaisesRegex(ValueError, "must exceed"):
            make_loop(constant_chunks, execute=8, rate=10.0, stale=0.5)


class MappingTest(unittest.TestCase):
    def test_missing_cameras_are_named_and_overrides_apply(self):
        robot = FakeRobot(FakeRobotConfig(cameras=("top",)))
        with self.assertRaisesRegex(MappingError, "observation.images.side"):
            ObservationMapper(METADATA, robot, "t", JOINTS)
        mapper = ObservationMapper(METADATA, robot, "t", JOINTS, {"observation.images.side": "top"})
        robot.connect()
        req = mapper.request(robot.get_observation())
        np.testing.assert_array_equal(req["observation.images.side"], req["observation.images.top"])
        self.assertEqual(robot.cameras["top"].reads, 1)

    def test_the_state_key_gets_the_joint_vector(self):
        meta = {"observation_keys": {"observation.state": {"dtype": "<f4", "shape": [3], "required": True}}}
        robot = FakeRobot(FakeRobotConfig())
        robot.connect()
        robot.position = np.array([1.0, 2.0, 3.0])
        req = ObservationMapper(meta, robot, "t", JOINTS).request(robot.get_observation())
        np.testing.assert_array_equal(req["observation.state"], np.array([1, 2, 3], np.float32))


class LeRobotInterfaceTest(unittest.TestCase):
    """The stand-in `Robot` and the fake robot against lerobot 0.4.4's own `Robot` class, read
    from its source (importing lerobot needs torch; python/requirements-lerobot.txt installs the
    package alone)."""

    def test_the_stand_in_has_lerobots_abstract_members(self):
        spec = importlib.util.find_spec("lerobot")
        self.assertIsNotNone(spec, "lerobot is not installed: python/setup.sh installs it (no dependencies)")
        source = Path(spec.submodule_search_locations[0]) / "robots" / "robot.py"
        tree = ast.parse(source.read_text())
        cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Robot")

        def abstract(node):
            return any(isinstance(d, ast.Attribute) and d.attr == "abstractmethod" for d in node.decorator_list)

        expected = {f.name for f in cls.body if isinstance(f, ast.FunctionDef) and abstract(f)}
        properties = {f.name for f in cls.body if isinstance(f, ast.FunctionDef)
                      and any(isinstance(d, ast.Name) and d.id == "property" for d in f.decorator_list)}
        self.assertEqual(expected, {"observation_features", "action_features", "is_connected", "connect",
                                    "is_calibrated", "calibrate", "configure", "get_observation", "send_action",
                                    "disconnect"})
        if not robot_api.LEROBOT:
            self.assertEqual(set(robot_api.Robot.__abstractmethods__), expected)
            for name in properties & expected:
                self.assertIsInstance(robot_api.Robot.__dict__[name], property, name)
        # The fake robot implements every one of them (it can be instantiated).
        robot = FakeRobot()
        self.assertIsInstance(robot, robot_api.Robot)
        for name in expected:
            self.assertTrue(hasattr(robot, name), name)


if __name__ == "__main__":
    unittest.main()
