"""Diffusion motion planner (paper §III-B): model code, training, checkpoints.

Modules, one idea each (import them directly; this package imports nothing, so that the
numpy-only ``features`` stays cheap for the data collector):

* ``features``   SceneState + earlier plans -> fixed-size condition arrays (ego frame)
* ``config``     PlannerConfig: every size and switch
* ``normalizer`` target min/max -> [-1, 1], condition mean/std (inside the model state)
* ``encoder``    Θ scene / H history / K kinematics encoders -> the FiLM condition vector
* ``unet``       conditional 1-D temporal U-Net ε_θ (two levels, FiLM in every residual block)
* ``policy``     DiffusionPlanner: compute_loss, predict (fast), predict_eager_reference
* ``fast``       the fast inference path (GEMM-exported trunk, tabulated FiLM, fused DDIM)
* ``ema``        EMA of weights
* ``dataset``    the on-disk .npz format (one file per split), load/save/validate/hash
* ``train``      TrainConfig; train(arrays, PlannerConfig, TrainConfig, val_arrays) -> (EMA model, metrics)
* ``checkpoint`` save_checkpoint / load_checkpoint (weights_only, validated)
* ``demo``       demo_scene(): a synthetic highway scene for tests and examples

Its latency is measured by ``comdrive bench planner`` (services/bench/planner.py).
"""
