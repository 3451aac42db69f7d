"""The simulation: weighting functions, ground truth and theory, the communication graph, the world as a
sans-IO model, scenario resolution, and the in-process lockstep runner."""
