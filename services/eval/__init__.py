"""Offline tools that drive the simulator in-process (no bus); they may import every service.

* ``cli``            the command lines of ``comdrive eval``, ``open-loop`` and ``collect``
* ``closed_loop``    the in-process runner and ``comdrive eval`` (sim -> planner cycle -> tracker)
* ``open_loop``      ``comdrive open-loop``: metrics on held-out expert data
* ``ablation``       ``comdrive ablate``: the paper's ablation tables
* ``collect``        ``comdrive collect``: expert rollouts -> the diffusion planner's dataset
* ``fewshot_build``  ``comdrive fewshot build|check``: render and label few-shot examples
  (the scene kinds in ``fewshot_recipes``)
* ``style_hook``     the style stream run synchronously inside an episode
* ``style_authority``  does a style decision change how the car drives?
* ``metrics``, ``report``  episode metrics; the evaluation table's columns and its JSON file
"""
