"""Files and robotics recordings: atomic writes (`fileio`), Velodyne/Ouster packet captures
(`captures`), ROS bags and MCAP (`recordings`) and the Rerun viewer (`rerun_view`)."""
