"""The centralized cycling decision maker, blender synchronisation, the fleet launcher, replay and the CLI."""
