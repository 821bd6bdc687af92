"""Thin rclpy nodes: simulator, evaluator, design_server, and message conversions.

Only this subpackage imports rclpy; the nodes declare parameters, create endpoints, convert
messages to arrays, call the core (physics/ learned/ optim/ bags/) and convert back.
"""
