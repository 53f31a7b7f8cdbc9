"""What the policy was trained on against what the robot offers, from the server's metadata
(`action_names`, `state_names`, `fps`, which a checkpoint's `dataset.json` gives; checkpoints
of earlier versions give none):

- the action's values go to the robot's keys by name, so a robot that lists its motors in
  another order still gets each joint's own target (a target sent to the wrong joint is the
  worst thing a client can do);
- the robot state the client sends (the joint positions, in the action's order) must be the
  state the policy was trained on;
- the chunks are executed at the rate the demonstrations were recorded at (one action per
  frame): faster would play the motions faster than demonstrated, and is refused;
- a robot of another type than the recording's (`robot_type`) is named in a note (an SO-100
  and an SO-101 share motor names and units, so it is not refused)."""

# A rate within 1 % of the training fps counts as that fps.
RATE_TOLERANCE = 0.01
# Without a training fps in the metadata (an older checkpoint): 15 Hz, the SO-101 guide's rate.
DEFAULT_RATE_HZ = 15.0


class ContractError(ValueError):
    pass


def action_keys(metadata: dict, robot_keys: list, given: list | None = None) -> tuple[list, list]:
    """The robot's keys in the order of the policy's action values, and notes to print.

    `robot_keys` are the robot's scalar action keys; `given` is `--action-keys` (the robot's
    keys in the policy's order, for data whose names are not the robot's)."""
    names = metadata.get("action_names")
    notes = []
    if given is not None:
        keys = list(given)
        twice = sorted({k for k in keys if keys.count(k) > 1})
        if twice:
            raise ContractError(f"--action-keys names {twice} more than once")
        if names is not None and keys != list(names):
            notes.append("the policy's action values → the robot's keys (--action-keys): "
                         + ", ".join(f"{n} → {k}" for n, k in zip(names, keys)))
        return keys, notes
    if names is None:
        notes.append("the server names no action values (a checkpoint from before dataset.json): the robot's own "
                     f"key order {list(robot_keys)} is taken; check it is the training data's, or give --action-keys")
        return list(robot_keys), notes
    names = list(names)
    missing = [n for n in names if n not in robot_keys]
    uncommanded = [k for k in robot_keys if k not in names]
    if missing or uncommanded:
        parts = ([f"the robot has no {missing}"] if missing else []) + \
                ([f"nothing would command its {uncommanded}"] if uncommanded else [])
        raise ContractError(f"the policy's action values are {names}; {' and '.join(parts)} (the robot's keys: "
                            f"{list(robot_keys)}); give the robot's keys in the policy's order with --action-keys")
    if names != list(robot_keys):
        notes.append(f"the robot lists its keys as {list(robot_keys)}; commanding them in the policy's order {names}")
    return names, notes


def check_state(metadata: dict, joint_keys: list) -> None:
    """Refuses a policy whose robot state is not the joint positions the client sends (in the
    order of `joint_keys`, the policy's action order)."""
    state_names = metadata.get("state_names")
    if not metadata.get("proprio_dim") or state_names is None:
        return
    state_names = list(state_names)
    action_names = metadata.get("action_names")
    if state_names == list(joint_keys) or (action_names is not None and state_names == list(action_names)):
        return
    raise ContractError(f"the policy's robot state is {state_names}; the client sends the joint positions "
                        f"{list(joint_keys)} as the state, which is not it")


def control_rate(metadata: dict, asked: float | None, max_rate_hz: float) -> tuple[float, list]:
    """The rate to run at (`asked`, else the training data's fps, else DEFAULT_RATE_HZ) and
    notes to print; a rate above the training fps is refused."""
    fps = metadata.get("fps")
    notes = []
    if fps is None:
        rate = DEFAULT_RATE_HZ if asked is None else asked
        notes.append(f"the server gives no training frame rate (a checkpoint from before dataset.json): running "
                     f"at {rate:g} Hz; check it is the rate the demonstrations were recorded at")
        return rate, notes
    fps = float(fps)
    if asked is None:
        if fps > max_rate_hz:
            raise ContractError(f"the policy's data was recorded at {fps:g} fps, above the client's {max_rate_hz:g} Hz "
                                "limit; give a lower --rate-hz (its motions then play slower than demonstrated)")
        return fps, notes
    if asked > fps * (1 + RATE_TOLERANCE):
        raise ContractError(f"--rate-hz {asked:g} is faster than the {fps:g} fps the policy's actions were recorded "
                            f"at: it would play them {asked / fps:.2g}× faster than demonstrated; run at {fps:g} Hz "
                            "(the default) or slower")
    if asked < fps * (1 - RATE_TOLERANCE):
        notes.append(f"running at {asked:g} Hz, below the {fps:g} fps the policy's actions were recorded at: its "
                     f"motions play {fps / asked:.2g}× slower than demonstrated")
    return asked, notes


def robot_type_notes(metadata: dict, robot) -> list:
    """A note when the robot is not of the type the training data was recorded with."""
    trained = metadata.get("robot_type")
    here = getattr(robot, "robot_type", None) or getattr(robot, "name", None)
    if trained is None or here is None or trained == here:
        return []
    return [f"the policy's data was recorded with a {trained} robot; this one is a {here}: check that its "
            "motors, units and calibration are the recording's"]
