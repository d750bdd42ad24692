"""Hand-written policies: multi-agent A*, PIBT, LaCAM, BFS, belief-greedy and the memoryless baselines."""
