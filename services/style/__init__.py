"""Style stream: the VLM-guided weight adjuster (paper §III-C).

Pure logic lives here and never touches the bus:

* :mod:`services.style.facts` — :class:`SceneFacts`, the scene summary put in the prompt.
* :mod:`services.style.fewshot` — the few-shot dataset on disk and nearest-example selection.
* :mod:`services.style.prompting` — sandboxed Jinja2 prompt templates -> chat messages.
* :mod:`services.style.backends` — VQA backends (``mock://``, ``ollama://``, ``openai+http://``).
* :mod:`services.style.answer` — the answer schema and :func:`parse_answer`, the gate in front
  of :func:`services.common.weights.apply`.
"""
