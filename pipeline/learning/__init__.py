"""Learned models: the fusion network, its training (one process or data-parallel), the temporal
model and the drone-type classifier, with their inference."""
