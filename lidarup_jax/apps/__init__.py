"""The ``lidarup`` sub-commands behind `lidarup_jax.apps.cli` (argparse namespaces in, exit statuses out).

``common`` (what they share: one-line errors, model / sensor lookup, compilation cache, input
discovery, per-file output), ``upsample`` (point-cloud files), ``robotics`` (ROS bags / MCAP
recordings and .pcap captures), ``show`` (PNGs and the Rerun view). Library modules never
import this package; it imports them.
"""
