"""Rendering: procedural cities, the off-screen backend, cameras, trajectories and render-trajectory."""
