"""The coordinator process: the centralized cycling decision maker and blender synchronisation."""
