"""packcool_bag: recorder node and bag replay / analysis tools."""
