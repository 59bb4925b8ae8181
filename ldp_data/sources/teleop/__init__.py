"""Teleop recordings (MCAP, ROS 1 bags, rosbag2 directories) -> fixed-rate episodes."""

from ldp_data.sources.teleop.ingest import TeleopIngest, ingest_recording, iter_ingest, open_recording
from ldp_data.sources.teleop.mapping import TeleopMapping, load_mapping, parse_mapping

__all__ = ["TeleopIngest", "TeleopMapping", "ingest_recording", "iter_ingest", "load_mapping", "open_recording", "parse_mapping"]
