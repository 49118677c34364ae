"""Pictures and meshio exports of trajectories, ground truth or predicted (docs/spec.md §2)."""
