"""packcool_controller: policies for the pack-cooling plant and the controller node."""
