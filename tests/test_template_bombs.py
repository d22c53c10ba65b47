"""Prompt templates that would build gigabytes or compute for minutes in one call in C: each is
refused before the call runs (services/style/sandbox.py).

"Before it runs" is shown without a clock, so that a loaded machine cannot change the verdict: the
render's own time limit is lifted for the test, so only the sandbox's size predictions can refuse
the bomb, and the memory traced during the render stays far below what the call would build."""

from __future__ import annotations

import shutil
import tracemalloc
from pathlib import Path

import pytest

from services.style import prompting
from services.style.prompting import DEFAULT_TEMPLATE_DIR, PromptBuilder, PromptTemplateError

BOMBS = {
    "replace_filter": '{{ ("x" * 30000)|replace("x", "y" * 30000) }}',
    "replace_method": '{{ ("x" * 30000).replace("x", "y" * 30000) }}',
    "replace_empty": '{{ ("x" * 30000).replace("", "y" * 30000) }}',
    "power_tower": "{{ (((10 ** 64) ** 64) ** 64) ** 64 }}",
    "products": "{% set a = 10 ** 64 %}{% set b = a * a * a * a %}{% set c = b * b * b * b %}"
                "{{ (c * c * c * c * c * c * c * c)|length }}",
    "join_separator": '{{ (["a"] * 49999)|join("b" * 99999) }}',
    "join_method": '{{ ("b" * 99999).join(["a"] * 49999) }}',
    "indent": '{{ ("a\\n" * 49999)|indent(99999) }}',
    "wordwrap": '{{ ("a " * 49999)|wordwrap(2, true, "b" * 99999) }}',
    "format_fields": '{{ ("{0}" * 33000).format("z" * 99999) }}',
    "percent_fields": '{{ ("%(a)s" * 20000) % {"a": "z" * 99999} }}',
    "format_filter": '{{ ("%s" * 50000)|format("z" * 99999) }}',
    "expandtabs": '{{ ("\\t" * 99999).expandtabs(99999) }}',
    "translate": '{{ ("a" * 99999).translate({97: "z" * 99999}) }}',
}
INJECT_AT_LINE = 7  # a plain-text line of prompts/system.md.j2


@pytest.mark.parametrize("case", list(BOMBS))
def test_a_template_bomb_is_refused_before_it_goes_off(case: str, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(prompting, "MAX_RENDER_S", 3600.0)  # no time limit to fall back on
    directory = tmp_path / "prompts"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, directory)
    system = directory / "system.md.j2"
    lines = system.read_text().splitlines()
    lines.insert(INJECT_AT_LINE - 1, "Note: " + BOMBS[case])
    system.write_text("\n".join(lines) + "\n")
    builder = PromptBuilder(directory)
    tracemalloc.start()
    try:
        with pytest.raises(PromptTemplateError) as err:
            builder.render_system()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert "sandbox violation" in err.value.reason and err.value.line == INJECT_AT_LINE, err.value
    assert "took longer" not in err.value.reason, err.value
    assert peak < 100 * 2**20, peak / 2**20
    system.write_text("\n".join(lines[:INJECT_AT_LINE - 1] + lines[INJECT_AT_LINE:]) + "\n")
    assert PromptBuilder(directory).render_system()  # the same directory renders without the bomb
