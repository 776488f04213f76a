"""The arena's robots reached over ROS 2 (the ``ros2`` extra: rclpy and the message packages).

* :mod:`world.ros2.contract`: the one place of topic names, message types, QoS, frames, units
  and the conversions between the arena's millimetres and degrees and ROS's metres and
  radians (REP 103, REP 105);
* :mod:`world.ros2.observe`: eq. 25's observation from readings in the arena's units (pure);
* :mod:`world.ros2.link`: one rclpy node that commands the robots and collects a step's
  readings;
* :mod:`world.ros2.world`: ``[world] kind = "ros2"``, a :class:`world.base.World` whose
  physics are those robots;
* :mod:`world.ros2.sim`: ``wolfpack ros2 sim``, the arena's Kheperas as ROS 2 robots;
* :mod:`world.ros2.bag`: rosbag2 files of the contract's messages (``rosbags``).

Nothing outside this package (and the shells that use it) imports rclpy.
"""
