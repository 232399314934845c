"""Missions and what both processes share: bathymetry maps, geodesy, the vehicle I/O types."""
