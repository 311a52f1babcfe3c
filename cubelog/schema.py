"""The cubelog log schema: the topics a cubelog-ready vehicle logs, with types, units and frames.

This is the single source of truth for the synthetic logs the simulator writes and for the
built-in mapping preset that reads them back. ``docs/log-schema.md`` explains it for people who
want to log their own vehicle. All values are SI, body frame FRD, world frame NED.
"""

from __future__ import annotations

from dataclasses import dataclass

SCHEMA_NAME = "cubelog"
SCHEMA_VERSION = 1

BODY_FRAME = "base_link_frd"
WORLD_FRAME = "world_ned"

THRUST_JOINTS = ("thrust_1", "thrust_2", "thrust_3", "thrust_4")
SERVO_JOINTS = ("servo_1", "servo_2")


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the schema.

    Attributes:
        name: ROS topic name.
        type: ROS 2 message type.
        frame_id: ``header.frame_id`` written.
        fields: Leaf field path to (unit, meaning).
        rate: Which rate it is logged at (a scenario rate key).
    """

    name: str
    type: str
    frame_id: str
    fields: dict[str, tuple[str, str]]
    rate: str


def _xyz(prefix: str, unit: str, meaning: str) -> dict[str, tuple[str, str]]:
    return {f"{prefix}.{a}": (unit, f"{meaning}, {a}") for a in "xyz"}


def _quat(prefix: str, meaning: str) -> dict[str, tuple[str, str]]:
    return {f"{prefix}.{a}": ("1", f"{meaning}, {a}") for a in "xyzw"}


IMU = TopicSpec(
    "/imu",
    "sensor_msgs/msg/Imu",
    BODY_FRAME,
    {
        **_xyz("angular_velocity", "rad/s", "gyro, body FRD"),
        **_xyz("linear_acceleration", "m/s^2", "specific force (accelerometer), body FRD"),
    },
    "imu",
)
ATTITUDE = TopicSpec(
    "/attitude",
    "geometry_msgs/msg/QuaternionStamped",
    WORLD_FRAME,
    _quat("quaternion", "attitude estimate, rotation body FRD -> world NED"),
    "attitude",
)
MOCAP_POSE = TopicSpec(
    "/mocap/pose",
    "geometry_msgs/msg/PoseStamped",
    WORLD_FRAME,
    {
        **_xyz("pose.position", "m", "body origin position, world NED"),
        **_quat("pose.orientation", "attitude, body FRD -> world NED"),
    },
    "mocap",
)
SETPOINT = TopicSpec(
    "/control/setpoint",
    "geometry_msgs/msg/PoseStamped",
    WORLD_FRAME,
    {
        **_xyz("pose.position", "m", "position setpoint, world NED"),
        **_quat("pose.orientation", "attitude setpoint, body FRD -> world NED"),
    },
    "setpoint",
)
THRUST_CMD = TopicSpec(
    "/actuators/thrust_command",
    "sensor_msgs/msg/JointState",
    BODY_FRAME,
    {f"effort[{i}]": ("N", f"thrust command C1[{i}] of thruster {i + 1}") for i in range(4)},
    "control",
)
SERVO_CMD = TopicSpec(
    "/actuators/servo_command",
    "sensor_msgs/msg/JointState",
    BODY_FRAME,
    {f"position[{i}]": ("rad", f"servo angle command C2[{i}] (axis {i + 1})") for i in range(2)},
    "control",
)
SERVO_MEAS = TopicSpec(
    "/actuators/servo_measured",
    "sensor_msgs/msg/JointState",
    BODY_FRAME,
    {f"position[{i}]": ("rad", f"measured servo angle of axis {i + 1}") for i in range(2)},
    "servo",
)
WRENCH_DES = TopicSpec(
    "/control/wrench_desired",
    "geometry_msgs/msg/WrenchStamped",
    BODY_FRAME,
    {
        **_xyz("wrench.force", "N", "desired body force including the ESC dither, FRD"),
        **_xyz("wrench.torque", "N m", "desired body torque, FRD"),
    },
    "control",
)
DITHER = TopicSpec(
    "/esc/dither",
    "geometry_msgs/msg/Vector3Stamped",
    BODY_FRAME,
    _xyz("vector", "N", "ESC dither d = [d1, d1, d2] added to the force command, FRD"),
    "control",
)
COM_EST = TopicSpec(
    "/esc/com_estimate",
    "geometry_msgs/msg/PointStamped",
    BODY_FRAME,
    _xyz("point", "m", "onboard CoM estimate p_hat, body FRD"),
    "control",
)
COM_TRUE = TopicSpec(
    "/truth/com",
    "geometry_msgs/msg/PointStamped",
    BODY_FRAME,
    _xyz("point", "m", "true CoM of vehicle and payload, body FRD (synthetic logs only)"),
    "truth",
)

TOPICS: tuple[TopicSpec, ...] = (
    IMU,
    ATTITUDE,
    MOCAP_POSE,
    SETPOINT,
    THRUST_CMD,
    SERVO_CMD,
    SERVO_MEAS,
    WRENCH_DES,
    DITHER,
    COM_EST,
    COM_TRUE,
)

JOINT_NAMES: dict[str, tuple[str, ...]] = {
    THRUST_CMD.name: THRUST_JOINTS,
    SERVO_CMD.name: SERVO_JOINTS,
    SERVO_MEAS.name: SERVO_JOINTS,
}

BY_NAME: dict[str, TopicSpec] = {t.name: t for t in TOPICS}
