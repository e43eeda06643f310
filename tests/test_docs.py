"""The README's parameter list is generated from the one parameter table."""
import re
from pathlib import Path

from peterfmu.cli import params_markdown

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_parameter_table_is_the_generated_one():
    text = README.read_text()
    block = re.search(r"<!-- parameter-table -->\n(.*?)\n<!-- /parameter-table -->", text, re.S).group(1)
    assert block == params_markdown(), "regenerate: peterfmu params --markdown"


def test_readme_quick_start_has_exactly_the_two_commands_ci_runs():
    text = README.read_text()
    quick = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    commands = re.findall(r"```bash\n(.*?)\n```", quick, re.S)
    assert len(commands) == 2
    ci = (README.parent / ".ci" / "run").read_text()
    assert commands[1] in ci
