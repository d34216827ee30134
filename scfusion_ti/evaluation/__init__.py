"""Evaluation: voxel metrics (`metrics`) shared by the sub-map and the scene-level evaluation."""
