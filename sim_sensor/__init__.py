"""Synthetic labelled rooms, trajectories and a pyrender depth camera."""
