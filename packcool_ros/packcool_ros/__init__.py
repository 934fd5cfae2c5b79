"""Shared ROS 2 pieces of the packcool nodes: QoS, parameters, diagnostics, the node runner, node processes."""
