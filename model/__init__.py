"""Two-stream PointPillars detector."""
