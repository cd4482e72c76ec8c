"""README.md documents every declared parameter, and nothing else, with its unit and default."""

from conftest import TOP
from helpers.parameter_tables import BEGIN, END, tables


def test_readme_parameter_tables_match_the_declarations():
    readme = (TOP / 'README.md').read_text()
    assert BEGIN in readme and END in readme
    shipped = readme[readme.index(BEGIN):readme.index(END) + len(END)] + '\n'
    assert shipped == tables(), ('README.md parameter tables are stale: regenerate with '
                                 '.ci/ros python test/helpers/parameter_tables.py')


def test_readme_opens_with_the_two_commands_the_ci_runs():
    readme = (TOP / 'README.md').read_text()
    first_block = readme.split('```bash\n', 1)[1].split('```', 1)[0]
    assert first_block.splitlines()[0].startswith('bash .ci/main')
    assert first_block.splitlines()[1].startswith('bash .ci/test')
    assert 'bash "$top/.ci/test"' in (TOP / '.ci/run').read_text()
