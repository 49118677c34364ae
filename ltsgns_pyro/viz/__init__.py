"""Pictures and meshio exports of trajectories, ground truth or predicted (SPEC §2)."""
