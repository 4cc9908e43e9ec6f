"""Drawing frames and plotting curves: what tasks, runs and planners draw with."""
