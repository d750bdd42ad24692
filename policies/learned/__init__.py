"""Learned policies: Rainbow DQN with APF shaping and MAPPO, their training and their NumPy inference."""
