"""3DGS PLY export/import: values round-trip, renders match, bad files are named."""
import numpy as np
import pytest
import torch

from mmdslam_ros.camera import Camera
from mmdslam_ros.mapping.gaussians import LINE, STABLE, SURFACE, GaussianModel
from mmdslam_ros.mapping.mapper import Mapper
from mmdslam_ros.mapping.ply import load_ply, property_names, read_ply_vertices, save_ply
from mmdslam_ros.mapping.rasterizer import render


def crafted_model(sh_degree=1, n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = GaussianModel(sh_degree=sh_degree)
    means = torch.rand(n, 3, generator=g) * torch.tensor([2.0, 1.5, 1.0]) \
        + torch.tensor([-1.0, -0.75, 2.0])
    q = torch.randn(n, 4, generator=g)
    rows = GaussianModel.new_rows(means, torch.rand(n, 3, generator=g) * 0.05 + 0.01,
                                  torch.rand(n, 3, generator=g), 0.7,
                                  q / q.norm(dim=1, keepdim=True), sh_degree=sh_degree)
    rows['sh_rest'] = torch.randn(rows['sh_rest'].shape, generator=g) * 0.1
    m.append(rows)
    m.types[: n // 3] = LINE
    m.types[n // 3: 2 * n // 3] = SURFACE
    m.promote(torch.arange(0, n, 2))
    m.tss[:] = 3
    return m


def draw(m):
    cam = Camera(50.0, 50.0, 31.5, 23.5, 64, 48)
    colors = m.render_colors()
    return render(m.means, m.params['quats'], m.effective_scales(), m.opacities(), colors,
                  cam, np.eye(4), sh_degree=None if m.sh_degree == 0 else m.sh_degree,
                  backend='torch')


@pytest.mark.parametrize('degree', [0, 1])
def test_round_trip_values_and_render(tmp_path, degree):
    m = crafted_model(degree)
    path = save_ply(m, tmp_path / 'map.ply')
    assert path.read_bytes().startswith(b'ply\nformat binary_little_endian 1.0\n')
    back = load_ply(path)
    assert back.sh_degree == degree and len(back) == len(m)
    assert torch.equal(back.types, m.types) and torch.equal(back.states, m.states)
    assert torch.equal(back.tss, m.tss)
    assert int((back.states == STABLE).sum()) == len(m) // 2
    for name in ('means', 'opacity_logits', 'sh_dc', 'sh_rest'):
        assert torch.allclose(back.params[name], m.params[name].detach(), atol=1e-6), name
    q = m.params['quats'].detach()
    assert torch.allclose(back.params['quats'], q / q.norm(dim=1, keepdim=True), atol=1e-6)
    assert torch.allclose(back.effective_scales(), m.effective_scales().detach(), rtol=1e-5)
    assert back.free_parameter_count() == m.free_parameter_count()
    with torch.no_grad():
        a, b = draw(m), draw(back)
    assert a.alpha.max() > 0.5
    assert torch.allclose(a.color, b.color, atol=1e-5)
    assert torch.allclose(a.depth, b.depth, atol=1e-4)


def test_header_is_standard_3dgs(tmp_path):
    path = save_ply(crafted_model(0, n=5), tmp_path / 'm.ply')
    v = read_ply_vertices(path)
    assert list(v.dtype.names) == property_names(0)
    assert property_names(0)[:9] == ['x', 'y', 'z', 'nx', 'ny', 'nz', 'f_dc_0', 'f_dc_1',
                                     'f_dc_2']
    assert 'f_rest_8' in property_names(1) and 'f_rest_9' not in property_names(1)


def test_mapper_save_and_from_ply(tmp_path):
    m = crafted_model(0)
    save_ply(m, tmp_path / 'a.ply')
    mapper = Mapper.from_ply(tmp_path / 'a.ply', device='cpu')
    cam = Camera(50.0, 50.0, 31.5, 23.5, 64, 48)
    color, depth, alpha = mapper.render(cam, np.eye(4))
    assert color.dtype == np.uint8 and color.max() > 0
    mapper.save_ply(tmp_path / 'b.ply')
    a, b = read_ply_vertices(tmp_path / 'a.ply'), read_ply_vertices(tmp_path / 'b.ply')
    for name in a.dtype.names:   # exp/log of the scales may move the last bit
        assert np.allclose(a[name], b[name], rtol=1e-6, atol=1e-7), name


def test_bad_files_are_named(tmp_path):
    bad = tmp_path / 'bad.ply'
    bad.write_bytes(b'not a ply')
    with pytest.raises(ValueError, match='not a PLY'):
        load_ply(bad)
    path = save_ply(crafted_model(0, n=10), tmp_path / 'ok.ply')
    data = path.read_bytes()
    (tmp_path / 'short.ply').write_bytes(data[:-20])
    with pytest.raises(ValueError, match='truncated'):
        load_ply(tmp_path / 'short.ply')
    (tmp_path / 'ascii.ply').write_bytes(data.replace(b'binary_little_endian', b'ascii', 1))
    with pytest.raises(ValueError, match='not supported'):
        load_ply(tmp_path / 'ascii.ply')
    with pytest.raises(ValueError, match='cannot read'):
        load_ply(tmp_path / 'missing.ply')


def test_failed_save_keeps_previous_map_whole(tmp_path, monkeypatch):
    """A save that dies mid-write (kill, full disk) leaves the last map as it was."""
    import mmdslam_ros.mapping.ply as ply

    path = tmp_path / 'map.ply'
    save_ply(crafted_model(n=30), path)
    before = path.read_bytes()

    def dying_chunks():
        yield b'ply\nformat binary_little_endian 1.0\n'
        raise OSError('No space left on device')

    with pytest.raises(OSError, match='No space'):
        ply.write_atomic(path, dying_chunks())
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ['map.ply']  # no temporary left behind
    save_ply(crafted_model(n=40, seed=1), path)
    assert len(read_ply_vertices(path)) == 40
