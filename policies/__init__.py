"""Everything that turns an observation into an action, behind one interface (base.Policy):
Rainbow DQN + APF (rainbow.py, train.py), multi-agent A* (astar.py), MAPPO (mappo.py), references
(bfs.py, belief_greedy.py); load any of them with registry.load_policy."""
