"""The drive world: town, traffic, vehicle motion, camera rendering and phone GPS (issue 3)."""
