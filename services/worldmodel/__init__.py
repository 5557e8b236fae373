"""World models: ParticleFormer (paper section 3), training, checkpoints and the served rollout API.

Entry points: ``services.worldmodel.checkpoint.load_world_model(path, device)`` -> ``WorldModel``
(see ``registry``), ``services.worldmodel.train.train(...)``, and ``pf train`` (``cli``).
"""
