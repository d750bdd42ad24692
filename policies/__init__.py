"""Everything that turns an observation into an action, behind one interface (`base.Policy`),
sorted by kind: `learned/` (Rainbow DQN + APF, MAPPO, their training and NumPy inference),
`planners/` (multi-agent A*, PIBT, LaCAM, the hand-written baselines), `features/` (the belief
map, the egocentric crop). Load any of them — or your own — with `registry.load_policy`."""
