"""The field node's config: which devices, where the geographic zero is, how the LiDAR is mounted."""

from __future__ import annotations

from dataclasses import dataclass

from aerotwin.bus_schema.keys import ANY_FLEET, DEFAULT_FLEET
from aerotwin.common.config import ServiceConfig, option
from aerotwin.core.scenario import SCENARIO

# The sim's default zero (Chattanooga, the paper's site), so a field flight and a sim share a frame by default.


@dataclass
class FieldConfig(ServiceConfig):
    """aerotwin field: a real drone (RPLIDAR A2 + MAVLink flight controller) onto the bus, published
    exactly as the sim publishes (telemetry + scan)."""

    SERVICE = "field"

    fleet: str = option(DEFAULT_FLEET, "fleet (one world, one map) the drone flies in; separate sessions share it to share a map")
    drone: str = option("d0", "drone name in the keys")
    geo_zero: list[float] = option(list(SCENARIO.geo_zero),
                                   "geographic zero lat,lon,h (deg, deg, m WGS84) of the world frame; the same zero puts "
                                   "separate sessions into one map")
    ground_height: float | None = option(None, "true height (m) of the take-off spot for the one-time altitude zeroing; "
                                         "default: the zero's h0 (take-off at the zero)")
    lidar_port: str = option("", "RPLIDAR serial device (e.g. /dev/ttyUSB0); empty: no LiDAR")
    lidar_baud: int = option(115200, "RPLIDAR A2M8 baud rate as shipped")
    lidar_express: bool = option(True, "express scan mode (checksummed capsules, 2× the sample rate of SCAN)")
    lidar_pwm: int = option(660, "motor PWM duty (Slamtec's default for ~10 Hz)")
    lidar_max_range: float = option(16.0, "A2M8's rated range, m; farther returns are noise")
    lidar_min_range: float = option(0.15, "A2's blind zone, m")
    lidar: str | None = option(None, "3D LiDAR over UDP: velodyne://HOST:PORT (HOST to bind, e.g. velodyne://0.0.0.0:2368; "
                            "?position=PORT for its GPS packets, default 8308) or ouster://SENSOR[:PORT] (with "
                            "--metadata); one Scan per rotation, deskewed with the MAVLink poses; default: none")
    metadata: str = option("", "the Ouster's metadata JSON (beam angles, packet format), as ouster-cli / the "
                               "sensor's web page save it")
    calibration: str = option("", "Velodyne calibration, ROS/nebula YAML or db.xml; default: the product's angles "
                                  "from its manual (the product is read from the packets)")
    emulate_pcap: str = option("", "replay this capture's packets over UDP at the recorded rate: into --lidar (the "
                                   "live path without a sensor), or without it to the capture's own ports on "
                                   "127.0.0.1 (the sensor for another aerotwin field)")
    mavlink: str = option("", "MAVLink connection: serial device or e.g. udpin:0.0.0.0:14550; empty: no telemetry")
    telemetry_block_s: float = option(0.05, "telemetry goes out in blocks of this many seconds of samples (~20 "
                                            "messages/s at any sensor rate; each scan flushes the block before it)")
    mavlink_baud: int = option(57600, "telemetry radio baud rate (SiK radios default to 57600)")
    sysid: int = option(1, "flight controller's MAVLink system id; messages from other ids are ignored and counted")
    mount_offset: list[float] = option([0.0, 0.0, -0.1], "LiDAR position in the body frame (m): under the frame")
    mount_rpy: list[float] = option([1.5707963267948966, 0.0, 0.0],
                                    "LiDAR rotation in the body frame (rad): rolled 90° so the scan plane is vertical "
                                    "and sweeps the ground across the track (a push-broom, as on the paper's M100)")
    align: bool = option(False, "correct the poses live by the field SLAM (LiDAR odometry, loop closure, GNSS prior) "
                                "before they leave; needs the field extra (pip install 'aerotwin[field]')")
    emulate: bool = option(False, "run against emulated devices on pseudo-terminals (demo without hardware)")
    emulate_faults: bool = option(False, "with --emulate: inject bad input (bad LiDAR checksums, a foreign MAVLink "
                                         "system id, a GPS fix loss 2–3 s into the flight) to show it is survived")
