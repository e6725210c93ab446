"""README.md, BENCHMARKS.md and docs/ against the commands and files they name.

Every `mmdslam ...` line in a ```bash block of README.md, BENCHMARKS.md or docs/*.md, and
every `mmdslam ...` span in the command column of a BENCHMARKS.md table, is parsed with the
CLI's own argparse parser, the one `cli.main` builds for it
(`build_parser(command_words(argv))`): nothing runs. `ros2 run mmdslam_ros X` must name a
console script, `ros2 launch mmdslam_ros F a:=b` a shipped launch file and arguments it
declares, `python -m M` an importable module. Links and images must point at files that
exist; the README's picture stays small.
"""
import ast
import contextlib
import importlib.util
import io
import re
import shlex
from pathlib import Path

import pytest

from mmdslam_ros.cli import build_parser, command_words

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / 'README.md', ROOT / 'BENCHMARKS.md', *sorted((ROOT / 'docs').glob('*.md'))]
FENCE = re.compile(r'^```(\w*)\n(.*?)^```', re.S | re.M)
SEPARATORS = {'&&', '||', ';', '|'}


def _segments(text: str):
    """Split one shell line into its commands, each without leading VAR=value words."""
    words = shlex.split(text, comments=True)
    segment: list = []
    for word in [*words, ';']:
        if word in SEPARATORS:
            while segment and re.fullmatch(r'[A-Z_][A-Z0-9_]*=\S*', segment[0]):
                segment.pop(0)
            if segment:
                yield segment
            segment = []
        else:
            segment.append(word)


def _block_lines(path: Path):
    """Yield (line number, text) of every shell line in the file's bash blocks."""
    text = path.read_text()
    for block in FENCE.finditer(text):
        if block.group(1) not in ('bash', 'sh', 'shell'):
            continue
        first = text.count('\n', 0, block.start(2)) + 1
        pending, start = '', None
        for i, line in enumerate(block.group(2).splitlines()):
            start = first + i if start is None else start
            if line.rstrip().endswith('\\'):
                pending += line.rstrip()[:-1] + ' '
                continue
            if (pending + line).strip():
                yield start, pending + line
            pending, start = '', None


def _table_commands(path: Path):
    """Yield (line number, text) of each code span in a table's `command` column."""
    column = None
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.startswith('|'):
            column = None
            continue
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if column is None:
            column = cells.index('command') if 'command' in cells else -1
        elif column >= 0 and not set(line) <= set('|-: ') and column < len(cells):
            for span in re.findall(r'`([^`]+)`', cells[column]):
                yield number, span


def _commands():
    found = []
    for path in DOCS:
        lines = list(_block_lines(path))
        if path.name == 'BENCHMARKS.md':
            lines += list(_table_commands(path))
        for number, text in lines:
            for argv in _segments(text):
                found.append(pytest.param(argv, id=f'{path.name}:{number}: {text.strip()}'))
    return found


COMMANDS = _commands()


def _kind(argv):
    if Path(argv[0]).name == 'mmdslam':
        return 'mmdslam'
    if argv[:2] in (['ros2', 'run'], ['ros2', 'launch']) and argv[2:3] == ['mmdslam_ros']:
        return argv[1]
    if Path(argv[0]).name.startswith('python') and argv[1:2] == ['-m']:
        return 'module'
    return None


def _console_scripts() -> set:
    return set(re.findall(r"'(\w+) = mmdslam_ros\.", (ROOT / 'setup.py').read_text()))


def _launch_arguments(path: Path) -> set:
    """Return the arguments a launch file declares (DeclareLaunchArgument, ARGUMENTS keys)."""
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', '') == \
                'DeclareLaunchArgument' and isinstance(node.args[0], ast.Constant):
            names.add(node.args[0].value)
        if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', '') == 'ARGUMENTS':
            names |= {k.value for k in node.value.keys}
    return names


def check_command(argv: list) -> str:
    """Return why `argv` would not start as written ('' when it would)."""
    kind = _kind(argv)
    if kind == 'mmdslam':
        args, err = None, io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                args = build_parser(command_words(argv[1:])).parse_args(argv[1:])
            except SystemExit as exc:
                if exc.code:
                    return err.getvalue().strip().splitlines()[-1]
        return getattr(args, '_import_error', '') or ''
    if kind == 'run':
        return '' if argv[3:4] and argv[3] in _console_scripts() else \
            f'no console script {argv[3:4]} in setup.py'
    if kind == 'launch':
        launch = ROOT / 'launch' / argv[3]
        if not launch.is_file():
            return f'no launch file {launch.name}'
        unknown = {a.split(':=')[0] for a in argv[4:] if ':=' in a} - _launch_arguments(launch)
        return f'{launch.name} declares no {sorted(unknown)}' if unknown else ''
    if kind == 'module':
        return '' if importlib.util.find_spec(argv[2]) else f'no module {argv[2]}'
    return ''


def test_docs_hold_the_commands_users_run():
    argvs = [p.values[0] for p in COMMANDS]
    kinds = [_kind(a) for a in argvs]
    assert kinds.count('mmdslam') >= 15, 'README / BENCHMARKS lost their mmdslam commands'
    assert {'run', 'launch'} <= set(kinds)
    readme = (ROOT / 'README.md').read_text()
    # The two commands for a fresh machine, exactly as written.
    assert '\nbash .ci/setup.sh && .venv/bin/mmdslam demo\n' in readme
    assert '\nbash .ci/test.sh\n' in readme
    assert (ROOT / '.ci' / 'setup.sh').is_file() and (ROOT / '.ci' / 'test.sh').is_file()


@pytest.mark.parametrize('argv', COMMANDS)
def test_command_parses_with_its_own_parser(argv):
    problem = check_command(argv)
    assert not problem, f'{shlex.join(argv)}: {problem}'


def test_a_wrong_command_is_named():
    assert 'unrecognized arguments: --no-such-option' in check_command(
        ['mmdslam', 'run', 'data', '--out', 'r', '--no-such-option'])
    assert 'required: --out' in check_command(['mmdslam', 'run', 'data'])
    assert 'invalid int value' in check_command(
        ['mmdslam', 'bench', 'tracking', '--stride', 'K'])
    assert check_command(['ros2', 'run', 'mmdslam_ros', 'nosuch'])
    assert 'no_such_arg' in check_command(
        ['ros2', 'launch', 'mmdslam_ros', 'slam.launch.py', 'no_such_arg:=1'])
    assert not check_command(['ros2', 'launch', 'mmdslam_ros', 'bag.launch.py', 'bag:=/r'])


def test_links_and_images_point_at_files():
    for path in DOCS:
        for target in re.findall(r'\]\(([^)#\s]+)(?:#[^)]*)?\)', path.read_text()):
            if not re.match(r'\w+://', target):
                assert (path.parent / target).exists(), f'{path.name} links to {target}'
    images = re.findall(r'!\[[^\]]*\]\(([^)]+)\)', (ROOT / 'README.md').read_text())
    assert images, 'README shows no picture of the demo'
    for image in images:
        assert (ROOT / image).stat().st_size < 150_000, f'{image} is not small'
