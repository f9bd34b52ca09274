"""The live 3-D view (``laif viz``) and the Foxglove scene of recordings."""
