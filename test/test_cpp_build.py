"""`cpp_build`: the one g++-at-first-use build of the package's C++ kernels."""
import ctypes
import shutil

import pytest

from mmdslam_ros import cpp_build

needs_gxx = pytest.mark.skipif(shutil.which('g++') is None, reason='no g++ on PATH')

SOURCE = 'extern "C" long long twice(long long x) { return 2 * x; }\n'


@needs_gxx
def test_a_build_is_cached_and_keyed_by_sources_flags_and_cpu(tmp_path, monkeypatch):
    monkeypatch.setenv('MMDSLAM_CACHE_DIR', str(tmp_path / 'cache'))
    src = tmp_path / 'twice.cpp'
    src.write_text(SOURCE)
    flags = ('-O2', '-shared', '-fPIC')
    lib = cpp_build.build('demo', (src,), flags)
    assert lib.is_file() and lib.is_relative_to(tmp_path / 'cache' / 'mmdslam_ros' / 'demo')
    twice = ctypes.CDLL(str(lib)).twice
    twice.restype, twice.argtypes = ctypes.c_longlong, [ctypes.c_longlong]
    assert twice(21) == 42
    # Cached: a second call compiles nothing (a missing compiler would fail it).
    monkeypatch.setenv('CXX', str(tmp_path / 'no-such-g++'))
    assert cpp_build.build('demo', (src,), flags) == lib
    # Other flags, another CPU or changed sources: another key, so a fresh build is needed.
    with pytest.raises(RuntimeError, match='no-such-g\\+\\+'):
        cpp_build.build('demo', (src,), flags + ('-DX',))
    monkeypatch.setattr(cpp_build, 'cpu_key', lambda: 'another CPU')
    with pytest.raises(RuntimeError, match='cannot run the compiler .*no-such-g'):
        cpp_build.build('demo', (src,), flags)


def test_no_compiler_and_a_failing_compile_are_named(tmp_path, monkeypatch):
    monkeypatch.setenv('MMDSLAM_CACHE_DIR', str(tmp_path / 'cache'))
    src = tmp_path / 'bad.cpp'
    src.write_text('this is not C++\n')
    monkeypatch.delenv('CXX', raising=False)
    monkeypatch.setattr(shutil, 'which', lambda name: None)
    with pytest.raises(RuntimeError, match=r'no C\+\+ compiler \(g\+\+\) on PATH'):
        cpp_build.build('bad', (src,), ('-shared',))
    monkeypatch.undo()
    if shutil.which('g++') is None:
        pytest.skip('no g++ on PATH')
    monkeypatch.setenv('MMDSLAM_CACHE_DIR', str(tmp_path / 'cache'))
    with pytest.raises(RuntimeError, match='failed: .*bad.cpp'):
        cpp_build.build('bad', (src,), ('-shared', '-fPIC'))
    assert not list((tmp_path / 'cache').rglob('*.so'))   # no half-built library left


def test_load_switched_off_or_failing_says_why_and_warns_once(tmp_path, monkeypatch):
    monkeypatch.setenv('MMDSLAM_CACHE_DIR', str(tmp_path / 'cache'))
    src = tmp_path / 'twice.cpp'
    src.write_text(SOURCE)
    status = {}
    monkeypatch.setenv('MMDSLAM_DEMO_CPP', '0')
    assert cpp_build.load('demo', (src,), ('-shared', '-fPIC'), 'MMDSLAM_DEMO_CPP',
                          'demo kernels', 'numpy', status) is None
    assert status['why'] == 'switched off by MMDSLAM_DEMO_CPP=0'
    monkeypatch.setenv('MMDSLAM_DEMO_CPP', '1')
    monkeypatch.setenv('CXX', str(tmp_path / 'no-such-g++'))
    with pytest.warns(RuntimeWarning, match='demo kernels unavailable, using numpy: '
                                            'building the demo kernels failed'):
        assert cpp_build.load('demo', (src,), ('-shared', '-fPIC'), 'MMDSLAM_DEMO_CPP',
                              'demo kernels', 'numpy', status) is None
    assert 'no-such-g++' in status['why']
    if shutil.which('g++') is None:
        return
    monkeypatch.delenv('CXX')
    lib = cpp_build.load('demo', (src,), ('-shared', '-fPIC'), 'MMDSLAM_DEMO_CPP',
                         'demo kernels', 'numpy', status)
    assert lib is not None and status['why'] == ''
    assert lib.twice(21) == 42
