"""Simulator backends behind the ``SoilSim`` facade: ``taichi`` (high fidelity) and ``light`` (the paper's model)."""
