"""Thin rclpy nodes: simulator, evaluator, design_server, and message conversions.

Only this subpackage imports rclpy; the nodes declare parameters, create endpoints, convert
messages to arrays, call the core (physics/ learned/ optim/ bags/) and convert back. Each
node is a module-level class in ``<name>.py`` (which imports rclpy and the messages at its
top); ``<name>_node.py`` is its process entry point (``ros2 run diffdesign_ros <name>``),
which sets the ROS environment up before it imports the class.
"""
