"""The robot client's rules added after an audit: latched holds, the start-pose check, bounded
options, the tracking bound, chunk length and server metadata, skipped ticks, driver errors,
action values mapped by name and the rate of the training data.
Built on test_robot's fakes (a fake clock, a tick-driven worker, the fake robot)."""

import contextlib
import io
import sys
import time
import unittest
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import run_robot  # noqa: E402
from gaussvla_robot.chunking import ChunkSchedule  # noqa: E402
from gaussvla_robot.contract import ContractError, action_keys, control_rate  # noqa: E402
from gaussvla_robot.fake import FakeRobot, FakeRobotConfig  # noqa: E402
from gaussvla_robot.loop import ControlLoop  # noqa: E402
from gaussvla_robot.observation import ObservationMapper  # noqa: E402
from gaussvla_robot.policy_worker import PolicyWorker  # noqa: E402
from gaussvla_robot.safety import SafetyLimits, UnsafeStart  # noqa: E402
from test_robot import JOINTS, METADATA, Clock, TickWorker  # noqa: E402


def loop_with(robot, make, mode="async", execute=4, delay=1, max_step=5.0, rate=10.0, stale=2.0, limits=None,
              clock=None, max_lead=None):
    clock = clock or Clock()
    robot.connect()
    worker = TickWorker(make, delay, rate, clock)
    mapper = ObservationMapper(METADATA, robot, "t", JOINTS)
    lim = SafetyLimits.build(JOINTS, limits or {j: (-100, 100) for j in JOINTS}, max_step, max_lead)
    sched = ChunkSchedule(mode, execute, METADATA["action_horizon"])
    loop = ControlLoop(robot, worker, mapper, lim, sched, rate, stale, clock=clock, sleep=clock.sleep)
    return loop, worker, clock


def quiet(fn, *a, **k):
    with contextlib.redirect_stderr(io.StringIO()):
        return fn(*a, **k)


class DroopRobot(FakeRobot):
    """j0 sags 0.8 below its goal (gravity on a P-only servo); j2 is a gripper closing on an
    object that stops it at 30."""

    def send_action(self, action):
        super().send_action(action)
        self.position[0] -= 0.8
        self.position[2] = max(self.position[2], 30.0)
        return action


class Blocked(FakeRobot):
    """j0 is stopped at 10 (an obstacle)."""

    def send_action(self, action):
        super().send_action(action)
        self.position[0] = min(self.position[0], 10.0)
        return action


class HoldTest(unittest.TestCase):
    def test_a_hold_repeats_the_last_command_so_the_arm_neither_sinks_nor_lets_go(self):
        robot = DroopRobot(FakeRobotConfig())
        robot.position = np.array([20.0, 0.0, 40.0])
        # One chunk: j0 to 20, the gripper to 20 (squeezing the object at 30); then silence.
        loop, _, _ = loop_with(robot, lambda n: np.array([[20.0, 0.0, 20.0]] * 8) if n == 0 else None,
                               mode="sync", execute=8, delay=0, max_step=20.0, stale=0.9)
        loop.run(steps=60)
        cmds = robot.commands()
        self.assertGreater(loop.stats["held_waiting"], 40)
        # Every hold after the chunk commands exactly the chunk's last action.
        after = cmds[9:]
        np.testing.assert_array_equal(after, np.tile([20.0, 0.0, 20.0], (len(after), 1)))
        self.assertAlmostEqual(robot.position[0], 19.2)  # the servo's droop, not a creep
        self.assertEqual(robot.position[2], 30.0)

    def test_the_first_hold_latches_the_measured_pose_once(self):
        robot = DroopRobot(FakeRobotConfig())
        robot.position = np.array([20.0, 0.0, 40.0])
        loop, _, _ = loop_with(robot, lambda n: None, delay=10**9)
        loop.run(steps=20)
        cmds = robot.commands()
        np.testing.assert_array_equal(cmds, np.tile([20.0, 0.0, 40.0], (20, 1)))

    def test_a_new_plan_relatches(self):
        chunks = [np.full((8, 3), 10.0), np.full((8, 3), 30.0)]
        loop, _, _ = loop_with(FakeRobot(FakeRobotConfig()), lambda n: chunks[min(n, 1)], mode="sync", execute=2,
                               delay=2, max_step=50.0)
        loop.run(steps=12)
        cmds = loop.robot.commands()[:, 0]
        # Hold at 0 (start), 2 of chunk 0 (10), hold at 10, 2 of chunk 1 (30), hold at 30.
        self.assertEqual(cmds.tolist()[:3], [0, 0, 0])
        self.assertIn(30.0, cmds.tolist())
        i = cmds.tolist().index(30.0)
        self.assertTrue((cmds[3:i] == 10.0).all())
        self.assertTrue((cmds[i:] == 30.0).all())


class StartTest(unittest.TestCase):
    def test_a_start_pose_outside_the_limits_is_refused_and_nothing_moves(self):
        robot = FakeRobot(FakeRobotConfig())
        robot.position = np.array([-95.0, 0.0, 0.0])
        limits = {j: (-40, 40) for j in JOINTS}
        loop, _, _ = loop_with(robot, lambda n: None, delay=10**9, limits=limits)
        with self.assertRaisesRegex(UnsafeStart, r"j0.pos at -95 \(limits \[-40, 40\]\)"):
            quiet(loop.run, steps=15)
        self.assertEqual(robot.sent, [])
        self.assertIn("UnsafeStart", loop.last_summary["error"])
        # Within the tolerance (1 % of the range) it starts; the hold moves it at most that far.
        robot = FakeRobot(FakeRobotConfig())
        robot.position = np.array([40.5, 0.0, 0.0])
        loop, _, _ = loop_with(robot, lambda n: None, delay=10**9, limits=limits)
        loop.run(steps=5)
        np.testing.assert_array_equal(robot.commands()[:, 0], [40.0] * 5)

    def test_run_robot_refuses_before_the_loop(self):
        class Args:
            action_keys = None
            map = []
            task = "t"
            limits = None
            max_step = 5.0
            max_lead = None
            replan_every = None
            mode = "async"
            no_blend = False
            rate_hz = 15.0
            stale_timeout_s = 1.0
            dry_run = True
            log = None

        class Policy:
            def get_server_metadata(self):
                return dict(METADATA)

        robot = FakeRobot(FakeRobotConfig(joint_limits={j: (-40, 40) for j in JOINTS}))
        robot.connect()
        robot.position = np.array([0.0, 55.0, 0.0])
        with self.assertRaisesRegex(SystemExit, "refusing to start.*j1.pos at 55"):
            run_robot.build(Args, robot, Policy)
        robot.position = np.zeros(3)
        with contextlib.redirect_stdout(io.StringIO()):
            worker, _, loop = run_robot.build(Args, robot, Policy)
        worker.stop()
        self.assertEqual(loop.limits.max_lead.tolist(), [20.0] * 3)
        self.assertEqual(worker._reconnect_s, 0.2)
        # Velocity keys (a mobile base's) are refused: holding one at its measured value drives on.
        Args.action_keys = "j0.pos,j1.pos,x.vel"
        with self.assertRaisesRegex(SystemExit, r"joint positions only; \['x.vel'\]"):
            run_robot.build(Args, robot, Policy)

    def test_closing_keeps_torque_on_every_bus_and_stops_a_base(self):
        from gaussvla_robot.robot_api import hold_position_and_close

        calls = []

        class Bus:
            def __init__(self, name):
                self.name = name

            def disconnect(self, disable_torque=True):
                calls.append((self.name, "torque off" if disable_torque else "torque kept"))

        class Arm:
            def __init__(self, name):
                self.bus = Bus(name)
                self.cameras = {}

        class Bimanual:
            def __init__(self):
                self.left_arm, self.right_arm, self.cameras = Arm("left"), Arm("right"), {}

            def stop_base(self):
                calls.append(("base", "stopped"))

            def disconnect(self):
                calls.append(("robot", "disconnect: torque off"))

        hold_position_and_close(Bimanual())
        self.assertEqual(calls, [("base", "stopped"), ("left", "torque kept"), ("right", "torque kept")])
        calls.clear()
        hold_position_and_close(Bimanual(), release=True)
        self.assertEqual(calls, [("base", "stopped"), ("robot", "disconnect: torque off")])


def build_args(**overrides):
    """run_robot's parsed options for build(), dry run, with `overrides`."""
    args = run_robot.parser().parse_args(["--dry-run", "--max-step", "5"])
    for k, v in overrides.items():
        setattr(args, k, v)
    return args


def policy_of(metadata, chunk=None):
    class Policy:
        def get_server_metadata(self):
            return dict(metadata)

        def infer(self, obs):
            return {"actions": np.array(chunk if chunk is not None else np.zeros((8, 3)))}

    return Policy


class ContractTest(unittest.TestCase):
    """The metadata's `action_names`, `state_names` and `fps` (a checkpoint's dataset.json)."""

    def test_each_action_value_goes_to_the_robot_key_of_its_name(self):
        names = ["j0.pos", "j1.pos", "j2.pos"]
        meta = dict(METADATA, action_names=names, fps=50.0)
        # The robot lists its motors in another order: each joint still gets its own value.
        robot = FakeRobot(FakeRobotConfig(joints=("j2.pos", "j0.pos", "j1.pos")))
        robot.connect()
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            worker, _, loop = run_robot.build(build_args(dry_run=False), robot,
                                              policy_of(meta, [[1.0, 2.0, 3.0]] * 8))
        self.assertIn("commanding them in the policy's order", out.getvalue())
        self.assertEqual(loop.mapper.joint_keys, names)
        loop.run(steps=20)
        worker.stop()
        last = robot.sent[-1][1]
        self.assertEqual((last["j0.pos"], last["j1.pos"], last["j2.pos"]), (1.0, 2.0, 3.0))
        self.assertEqual(robot.position.tolist(), [3.0, 1.0, 2.0])  # in the robot's order: j2, j0, j1

    def test_names_the_robot_lacks_or_keys_left_uncommanded_are_refused(self):
        robot_keys = ["j0.pos", "j1.pos", "j2.pos"]
        with self.assertRaisesRegex(ContractError, r"the robot has no \['wrist.pos'\].*--action-keys"):
            action_keys(dict(METADATA, action_names=["j0.pos", "j1.pos", "wrist.pos"]), robot_keys)
        with self.assertRaisesRegex(ContractError, r"nothing would command its \['j2.pos'\]"):
            action_keys(dict(METADATA, action_dim=2, action_names=["j0.pos", "j1.pos"]), robot_keys)
        # --action-keys pairs other names with the robot's keys, and says how.
        keys, notes = action_keys(dict(METADATA, action_names=["a", "b", "c"]), robot_keys, ["j1.pos", "j0.pos", "j2.pos"])
        self.assertEqual(keys, ["j1.pos", "j0.pos", "j2.pos"])
        self.assertIn("a → j1.pos, b → j0.pos, c → j2.pos", notes[0])
        with self.assertRaisesRegex(ContractError, r"\['j0.pos'\] more than once"):
            action_keys(METADATA, robot_keys, ["j0.pos", "j0.pos", "j2.pos"])
        # An older checkpoint names nothing: the robot's order, with a note to check it.
        keys, notes = action_keys(METADATA, robot_keys)
        self.assertEqual(keys, robot_keys)
        self.assertIn("names no action values", notes[0])
        # Through build(): refused before anything moves.
        robot = FakeRobot(FakeRobotConfig())
        robot.connect()
        with self.assertRaisesRegex(SystemExit, "the robot has no"):
            run_robot.build(build_args(), robot, policy_of(dict(METADATA, action_names=["x", "y", "z"])))
        # A typo in --action-keys is refused at start, not at the first command.
        with self.assertRaisesRegex(SystemExit, r"the robot has no action keys \['j9.pos'\]"), \
                contextlib.redirect_stdout(io.StringIO()):
            run_robot.build(build_args(action_keys="j0.pos,j1.pos,j9.pos"), robot, policy_of(METADATA))
        self.assertEqual(robot.sent, [])

    def test_the_state_sent_must_be_the_state_trained_on(self):
        robot = FakeRobot(FakeRobotConfig())
        robot.connect()
        meta = dict(METADATA, proprio_dim=3, action_names=["j0.pos", "j1.pos", "j2.pos"])
        with self.assertRaisesRegex(SystemExit, r"robot state is \['j0.vel', 'j1.vel', 'j2.vel'\]"):
            run_robot.build(build_args(), robot, policy_of(dict(meta, state_names=["j0.vel", "j1.vel", "j2.vel"])))
        with contextlib.redirect_stdout(io.StringIO()):
            worker, _, _ = run_robot.build(build_args(), robot, policy_of(dict(meta, state_names=meta["action_names"])))
        worker.stop()

    def test_another_robot_type_than_the_recordings_is_named(self):
        from gaussvla_robot.contract import robot_type_notes

        robot = FakeRobot(FakeRobotConfig())
        self.assertEqual(robot_type_notes(dict(METADATA, robot_type="gaussvla_fake"), robot), [])
        self.assertEqual(robot_type_notes(METADATA, robot), [])
        note = robot_type_notes(dict(METADATA, robot_type="so101_follower"), robot)
        self.assertIn("recorded with a so101_follower robot; this one is a gaussvla_fake", note[0])

    def test_the_rate_is_the_training_fps_and_faster_is_refused(self):
        meta = dict(METADATA, fps=10.0)
        self.assertEqual(control_rate(meta, None, 100.0), (10.0, []))
        self.assertEqual(control_rate(meta, 10.05, 100.0)[0], 10.05)  # within 1 %
        with self.assertRaisesRegex(ContractError, r"--rate-hz 20 is faster than the 10 fps.*2× faster"):
            control_rate(meta, 20.0, 100.0)
        rate, notes = control_rate(meta, 5.0, 100.0)
        self.assertEqual(rate, 5.0)
        self.assertIn("2× slower than demonstrated", notes[0])
        with self.assertRaisesRegex(ContractError, "above the client's 100 Hz"):
            control_rate(dict(METADATA, fps=200.0), None, 100.0)
        self.assertEqual(control_rate(METADATA, None, 100.0)[0], 15.0)
        robot = FakeRobot(FakeRobotConfig())
        robot.connect()
        with contextlib.redirect_stdout(io.StringIO()):
            worker, _, loop = run_robot.build(build_args(), robot, policy_of(meta))
        worker.stop()
        self.assertEqual(loop.rate_hz, 10.0)
        with self.assertRaisesRegex(SystemExit, "faster than the 10 fps"):
            run_robot.build(build_args(rate_hz=30.0), robot, policy_of(meta))


class CommandLineTest(unittest.TestCase):
    def test_a_fake_dry_run_end_to_end_and_a_refused_option(self):
        from openpi_client import websocket_client_policy

        class Policy:
            def __init__(self, host, port, api_key):
                pass

            def get_server_metadata(self):
                return dict(METADATA)

            def infer(self, obs):
                return {"actions": np.full((8, 3), 7.0)}

        real = websocket_client_policy.WebsocketClientPolicy
        websocket_client_policy.WebsocketClientPolicy = Policy
        try:
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                self.assertEqual(run_robot.main(["--fake", "--dry-run", "--duration-s", "0.4", "--rate-hz", "20"]), 0)
            self.assertIn("dry run", out.getvalue())
            with self.assertRaisesRegex(SystemExit, "exceeds the joint's whole limit range"), \
                    contextlib.redirect_stdout(io.StringIO()):
                run_robot.main(["--fake", "--dry-run", "--steps", "1", "--max-step", "500"])
        finally:
            websocket_client_policy.WebsocketClientPolicy = real
        import json

        summary = json.loads(out.getvalue().strip().splitlines()[-1])
        self.assertGreater(summary["executed"], 3)
        self.assertEqual(summary["error"], None)


class OptionTest(unittest.TestCase):
    def test_values_that_would_switch_rules_off_are_refused(self):
        ap = run_robot.parser()
        for argv in (["--rate-hz", "nan"], ["--rate-hz", "inf"], ["--rate-hz", "1e6"], ["--rate-hz", "0"],
                     ["--stale-timeout-s", "nan"], ["--stale-timeout-s", "inf"], ["--stale-timeout-s", "11"],
                     ["--max-step", "nan"], ["--max-step", "inf"], ["--max-step", "-1"], ["--max-step", "0"],
                     ["--max-lead", "inf"], ["--max-lead", "0"]):
            with self.subTest(argv=argv), self.assertRaises(SystemExit):
                quiet(ap.parse_args, argv)
        a = ap.parse_args(["--rate-hz", "100", "--stale-timeout-s", "10", "--max-step", "5", "--max-lead", "12"])
        self.assertEqual((a.rate_hz, a.stale_timeout_s, a.max_step, a.max_lead), (100.0, 10.0, 5.0, 12.0))
        for rate, stale in [(float("nan"), 1.0), (float("inf"), 1.0), (1e6, 1.0), (15.0, float("nan")),
                            (15.0, float("inf")), (15.0, 10.5)]:
            with self.subTest(rate=rate, stale=stale), self.assertRaises(ValueError):
                loop_with(FakeRobot(FakeRobotConfig()), lambda n: None, rate=rate, stale=stale)
        lim = {j: (-100, 100) for j in JOINTS}
        for step in (1e9, 201.0, float("nan"), float("inf"), {"j0.pos": 1.0, "j1.pos": 1.0, "j2.pos": 300.0}):
            with self.subTest(step=step), self.assertRaises(ValueError):
                SafetyLimits.build(JOINTS, lim, step)
        self.assertEqual(SafetyLimits.build(JOINTS, lim, 200.0).max_step.tolist(), [200.0] * 3)
        for lead in (float("nan"), -1.0, 0.0):
            with self.subTest(lead=lead), self.assertRaises(ValueError):
                SafetyLimits.build(JOINTS, lim, 5.0, lead)


class TrackingTest(unittest.TestCase):
    def test_a_blocked_joints_command_stays_near_it(self):
        robot = Blocked(FakeRobotConfig(max_relative_target=None))
        loop, _, _ = loop_with(robot, lambda n: np.array([[80.0, 0, 0]] * 8), mode="async", execute=4, delay=1,
                               max_step=5.0)
        loop.run(steps=30)
        c = robot.commands()[:, 0]
        self.assertEqual(robot.position[0], 10.0)
        # At most the default lead, 4 × max_step = 20, ahead of where it is.
        self.assertLessEqual(c.max(), 30.0)
        self.assertEqual(c[-1], 30.0)
        self.assertGreater(loop.limits.clipped_lead, 10)
        self.assertTrue((np.abs(np.diff(c)) <= 5.0).all())

    def test_the_lead_applies_to_the_gripper_and_can_be_set(self):
        robot = DroopRobot(FakeRobotConfig())
        robot.position = np.array([0.0, 0.0, 40.0])
        loop, _, _ = loop_with(robot, lambda n: np.array([[0.0, 0.0, 0.0]] * 8), mode="async", delay=0,
                               max_step=5.0, max_lead=7.0)
        loop.run(steps=30)
        c = robot.commands()
        self.assertEqual(c[-1, 2], 23.0)  # the object at 30, less the lead of 7
        s = SafetyLimits.build(JOINTS, {j: (-100, 100) for j in JOINTS}, 5.0)
        # The step bound wins: a command far from the arm moves toward it at max_step.
        np.testing.assert_array_equal(s.apply(np.array([50.0, 0, 0]), np.array([50.0, 0, 0]), np.zeros(3)),
                                      [45.0, 0, 0])


class ChunkTest(unittest.TestCase):
    def test_a_chunk_longer_or_shorter_than_the_horizon_is_refused(self):
        for rows in (40, 7, 0):
            with self.subTest(rows=rows):
                loop, _, _ = loop_with(FakeRobot(FakeRobotConfig()),
                                       lambda n: np.array([[float(i)] * 3 for i in range(rows)]).reshape(rows, 3),
                                       mode="sync", execute=4, delay=0, max_step=100.0)
                loop.run(steps=10)
                self.assertEqual(loop.stats["executed"], 0)
                self.assertEqual(loop.stats["chunks"], 0)
                self.assertGreaterEqual(loop.stats["misshaped_chunks"], 2)
                self.assertEqual(loop.stats["held"], 10)

    def test_a_reconnected_server_with_other_metadata_is_refused(self):
        class P:
            def __init__(self, meta, fail_after=None):
                self.meta, self.n, self.fail_after = meta, 0, fail_after

            def get_server_metadata(self):
                return self.meta

            def infer(self, obs):
                self.n += 1
                if self.fail_after and self.n > self.fail_after:
                    raise ConnectionResetError("server restarted")
                return {"actions": np.zeros((self.meta["action_horizon"], 6))}

        first = {"checkpoint": "runs/so101/pick", "action_dim": 6, "action_horizon": 10}
        servers = iter([P(first, fail_after=1), P(dict(first, checkpoint="runs/other/push", action_horizon=50)),
                        P(dict(first))])
        w = PolicyWorker(lambda: next(servers), reconnect_s=0.01)
        self.assertEqual(w.start(), first)
        replies = []
        for i in range(4):
            w.request({}, i)
            deadline = time.monotonic() + 5
            while (r := w.poll()) is None and time.monotonic() < deadline:
                time.sleep(0.005)
            replies.append(r[0] if isinstance(r[0], str) else r[0].shape)
        w.stop()
        self.assertEqual(replies[0], (10, 6))
        self.assertEqual(replies[1], "error")  # the drop
        self.assertEqual(replies[2], "error")  # the changed server
        self.assertIn("action_horizon, checkpoint", w.last_error if w.metadata_mismatches else "")
        self.assertEqual(w.metadata_mismatches, 1)
        self.assertEqual(replies[3], (10, 6))  # the same server back: used again
        # The names the client mapped its keys by, and the rate it runs at, must not change either.
        from gaussvla_robot.policy_worker import metadata_changes

        named = dict(first, action_names=["a", "b"], fps=15.0)
        self.assertEqual(metadata_changes(named, dict(named, action_names=["b", "a"], fps=30.0)), ["action_names", "fps"])


class ReconnectTest(unittest.TestCase):
    def test_a_reconnection_that_hangs_is_reported_and_taken_up_when_it_completes(self):
        import threading

        class P:
            def __init__(self, fail=False):
                self.fail = fail

            def get_server_metadata(self):
                return {"action_horizon": 2}

            def infer(self, obs):
                if self.fail:
                    raise ConnectionResetError("dropped")
                return {"actions": np.zeros((2, 3))}

        release, connects = threading.Event(), []

        def connect():
            connects.append(time.monotonic())
            if len(connects) == 1:
                return P(fail=True)
            release.wait()  # openpi-client's connection to a server that accepted and stalled
            return P()

        w = PolicyWorker(connect, reconnect_s=0.01, connect_timeout_s=0.2)
        w.start()

        def ask(i):
            w.request({}, i)
            deadline = time.monotonic() + 5
            while (r := w.poll()) is None and time.monotonic() < deadline:
                time.sleep(0.005)
            return r

        self.assertEqual(ask(0)[0], "error")  # the drop
        started = time.monotonic()
        r = ask(1)  # the reconnection hangs: an error after the timeout, not a silent wait
        self.assertEqual(r[0], "error")
        self.assertIn("did not complete the connection within 0.2 s", r[2])
        self.assertLess(time.monotonic() - started, 1.0)
        release.set()
        r = ask(2)  # the same attempt, completed, is taken up
        w.stop()
        self.assertEqual(r[0].shape, (2, 3))
        self.assertEqual(len(connects), 2)
        # An attempt that never completes is given up after three timeouts and another started.
        calls, hung = [], threading.Event()

        def connect_again():
            calls.append(time.monotonic())
            if len(calls) == 1:
                return P(fail=True)  # the first request drops
            if len(calls) == 2:
                hung.wait(60)  # the first reconnection never completes
            return P()

        w = PolicyWorker(connect_again, reconnect_s=0.01, connect_timeout_s=0.1)
        w.start()
        replies = [ask(i)[0] for i in range(6)]
        w.stop()
        hung.set()
        self.assertEqual(len(calls), 3, "the hung attempt was replaced once")
        self.assertEqual(replies[:2], ["error", "error"])
        self.assertNotIsInstance(replies[-1], str)


class TimingTest(unittest.TestCase):
    def test_a_slow_tick_is_not_caught_up_in_a_burst(self):
        clock = Clock()

        class Slow(FakeRobot):
            n = 0

            def get_observation(self):
                Slow.n += 1
                if Slow.n == 10:
                    clock.t += 0.19  # 1.9 periods at 10 Hz
                return super().get_observation()

        robot = Slow(FakeRobotConfig())
        sent_t = []
        orig = robot.send_action

        def timed(a):
            sent_t.append(clock.t)
            return orig(a)

        robot.send_action = timed
        loop, _, _ = loop_with(robot, lambda n: np.full((8, 3), 90.0), delay=0, max_step=5.0, clock=clock)
        loop.run(steps=16)
        self.assertGreaterEqual(np.diff(sent_t).min(), 0.1 - 1e-9)
        self.assertEqual(loop.stats["overruns"], 1)


class DriverErrorTest(unittest.TestCase):
    def test_a_driver_error_holds_reports_and_reraises(self):
        for fault in ("timeout", "nan", "serial"):
            with self.subTest(fault=fault):
                calls = {"n": 0}

                class Faulty(FakeRobot):
                    def get_observation(self):
                        calls["n"] += 1
                        obs = super().get_observation()
                        if calls["n"] == 12:
                            if fault == "timeout":
                                raise TimeoutError("front latest frame is too old: 612.0 ms")
                            if fault == "serial":
                                raise OSError("[Errno 5] Input/output error")
                            obs["j1.pos"] = float("nan")
                        return obs

                robot = Faulty(FakeRobotConfig())
                loop, _, _ = loop_with(robot, lambda n: np.array([[10.0 * n + i] * 3 for i in range(8)]),
                                       mode="sync", execute=8, delay=3)
                err = io.StringIO()
                with contextlib.redirect_stderr(err), self.assertRaises(Exception) as cm:
                    loop.run(steps=40)
                expected = {"timeout": TimeoutError, "serial": OSError, "nan": ValueError}[fault]
                self.assertIsInstance(cm.exception, expected)
                if fault == "nan":
                    self.assertIn("non-finite joint reading from the robot: j1.pos=nan", str(cm.exception))
                self.assertTrue(np.isfinite(robot.commands()).all())
                cmds = robot.commands()
                # One hold command after the fault: the last command again.
                np.testing.assert_array_equal(cmds[-1], cmds[-2])
                self.assertEqual(loop.last_summary["steps"], 11)
                self.assertIn("stopped by", err.getvalue())

    def test_a_failing_hold_is_ignored_and_the_error_kept(self):
        robot = FakeRobot(FakeRobotConfig())
        calls = {"n": 0}
        real = robot.send_action

        def send(a):
            calls["n"] += 1
            if calls["n"] >= 5:
                raise OSError("serial gone")
            return real(a)

        robot.send_action = send
        loop, _, _ = loop_with(robot, lambda n: None, delay=10**9)
        with self.assertRaisesRegex(OSError, "serial gone"):
            quiet(loop.run, steps=10)
        self.assertEqual(loop.last_summary["error"], "OSError: serial gone")


if __name__ == "__main__":
    unittest.main()
