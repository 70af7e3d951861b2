"""The ROS 2 messages and topics of echodrive's MCAP telemetry, and how records map to them.

Each control cycle becomes seven ``sensor_msgs/msg/Range`` messages, one per
HC-SR04 on ``/sonar/0`` .. ``/sonar/6`` (index 0 is the rightmost sensor,
as in :mod:`echodrive.layout`), and one ``echodrive_msgs/msg/MotorCommand``
on ``/motor_command``, all stamped with the cycle's host time. Every event
(watchdog, reconnect, recovery, device reset, the run's end ...) is an
``rcl_interfaces/msg/Log`` on ``/events``: its ``name`` is the event's kind
and its ``msg`` the event's fields as compact JSON, so Foxglove's Log panel
lists them and nothing is lost. ``/tf_static`` places each sensor's frame
(``sonar_I``) on ``base_link`` at its angle, where a viewer that draws
``Range`` messages (RViz) starts each reading. The definitions are the
``ros2msg`` text the MCAP ``ros2`` profile stores in each file's schemas,
dependencies appended as ROS 2 tools do.

Only the standard library and :mod:`echodrive.layout` are imported here.
"""

from __future__ import annotations

import math

from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, RANGE_MIN_M, SENSOR_ANGLES_DEG

PROFILE = "ros2"
#: Name of the metadata record holding the run's header (``{"header": JSON}``).
HEADER_METADATA = "echodrive-telemetry"
SONAR_TOPICS: tuple[str, ...] = tuple(f"/sonar/{i}" for i in range(NUM_SENSORS))
SONAR_FRAMES: tuple[str, ...] = tuple(f"sonar_{i}" for i in range(NUM_SENSORS))
MOTOR_TOPIC = "/motor_command"
EVENTS_TOPIC = "/events"
TF_STATIC_TOPIC = "/tf_static"
BASE_FRAME = "base_link"
FIELD_OF_VIEW_RAD = math.radians(15.0)  # [rad] the HC-SR04's effective beam (its datasheet)
ULTRASOUND = 0  # sensor_msgs/Range.ULTRASOUND

_SEPARATOR = "=" * 80 + "\n"
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"


def _definition(body: str, *dependencies: tuple[str, str]) -> str:
    """A message's ros2msg text with its dependencies appended (``MSG: pkg/Type`` sections)."""
    parts = [body]
    for name, text in dependencies:
        parts.append(f"{_SEPARATOR}MSG: {name}\n{text}")
    return "".join(parts)


RANGE_TYPE = "sensor_msgs/msg/Range"
RANGE_DEFINITION = _definition(
    "std_msgs/Header header\n"
    "uint8 ULTRASOUND=0\n"
    "uint8 INFRARED=1\n"
    "uint8 radiation_type\n"
    "float32 field_of_view\n"
    "float32 min_range\n"
    "float32 max_range\n"
    "float32 range\n",
    ("std_msgs/Header", _HEADER),
    ("builtin_interfaces/Time", _TIME),
)

MOTOR_TYPE = "echodrive_msgs/msg/MotorCommand"
MOTOR_DEFINITION = _definition(
    "# One control cycle: the command sent to the motors and what chose it.\n"
    "std_msgs/Header header\n"
    "uint32 device_time_us  # [us] the sensor frame's device clock (wraps at 2^32)\n"
    "uint8 seq  # the sensor frame's sequence number, which the command answers\n"
    "uint8 action  # the policy's Action: 0 FORWARD, 1 STOP, 2 LEFT, 3 RIGHT\n"
    "string action_name\n"
    "uint8 motion  # the Motion sent: the action, or a recovery manoeuvre (4..6)\n"
    "string motion_name\n"
    "int16 duty_left_permille  # [permille] the left motor's duty on the wire\n"
    "int16 duty_right_permille  # [permille]\n"
    "float32[] q_values  # the policy's value per action; empty when not recorded\n"
    "float64 latency_us  # [us] sensor frame received -> command sent\n",
    ("std_msgs/Header", _HEADER),
    ("builtin_interfaces/Time", _TIME),
)

LOG_TYPE = "rcl_interfaces/msg/Log"
LOG_DEFINITION = _definition(
    "uint8 DEBUG=10\n"
    "uint8 INFO=20\n"
    "uint8 WARN=30\n"
    "uint8 ERROR=40\n"
    "uint8 FATAL=50\n"
    "builtin_interfaces/Time stamp\n"
    "uint8 level\n"
    "string name\n"
    "string msg\n"
    "string file\n"
    "string function\n"
    "uint32 line\n",
    ("builtin_interfaces/Time", _TIME),
)
LOG_INFO, LOG_WARN = 20, 30
#: Events shown as warnings in a Log panel; every other kind is INFO.
WARNING_EVENTS = frozenset(
    {"watchdog_trip", "link_lost", "link_wait", "faulted_frame", "invalid_frame", "device_reset", "estop"}
)

TF_TYPE = "tf2_msgs/msg/TFMessage"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
TF_DEFINITION = _definition(
    "geometry_msgs/TransformStamped[] transforms\n",
    (
        "geometry_msgs/TransformStamped",
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
    ),
    ("std_msgs/Header", _HEADER),
    ("builtin_interfaces/Time", _TIME),
    (
        "geometry_msgs/Transform",
        "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    ),
    ("geometry_msgs/Vector3", _VECTOR3),
    ("geometry_msgs/Quaternion", _QUATERNION),
)

#: Every schema of a telemetry file: (message type, definition).
SCHEMAS: tuple[tuple[str, str], ...] = (
    (RANGE_TYPE, RANGE_DEFINITION),
    (MOTOR_TYPE, MOTOR_DEFINITION),
    (LOG_TYPE, LOG_DEFINITION),
    (TF_TYPE, TF_DEFINITION),
)


def stamp(t_ns: int) -> dict:
    """A ``builtin_interfaces/Time`` of a nanosecond UNIX time."""
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def range_message(t_ns: int, sensor: int, range_m: float) -> dict:
    """One sensor's reading: ``range_m`` [m], +inf for no echo (as the message defines)."""
    return {
        "header": {"stamp": stamp(t_ns), "frame_id": SONAR_FRAMES[sensor]},
        "radiation_type": ULTRASOUND,
        "field_of_view": FIELD_OF_VIEW_RAD,
        "min_range": RANGE_MIN_M,
        "max_range": RANGE_MAX_M,
        "range": range_m,
    }


def tf_static_message(t_ns: int, angles_deg=SENSOR_ANGLES_DEG) -> dict:
    """Each sensor's frame on ``base_link``: at the origin, turned by its angle about z."""
    transforms = []
    for frame, angle in zip(SONAR_FRAMES, angles_deg, strict=True):
        half = math.radians(angle) / 2.0
        transforms.append(
            {
                "header": {"stamp": stamp(t_ns), "frame_id": BASE_FRAME},
                "child_frame_id": frame,
                "transform": {
                    "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                    "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
                },
            }
        )
    return {"transforms": transforms}
