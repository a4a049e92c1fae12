"""PatchGAN discriminator, its position-augmented input, LSGAN loss, and the pool of fakes."""
import io

import pytest
import torch
from torch import nn

from stages.depth.discriminator import ImagePool, PatchDiscriminator, lsgan_loss, position_disparity_input


@pytest.mark.parametrize("h,w,out", [(24, 24, (1, 1)), (64, 96, (6, 10)), (96, 320, (10, 38))])
def test_discriminator_output_shapes(h, w, out):
    d = PatchDiscriminator(width=0.125)
    with torch.no_grad():
        y = d(torch.rand(2, 3, h, w))
    assert y.shape == (2, 1, *out)


def test_discriminator_release_layout():
    d = PatchDiscriminator()
    convs = [m for m in d.modules() if isinstance(m, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [64, 128, 256, 512, 1]
    assert all(c.kernel_size == (4, 4) for c in convs)
    assert [c.stride[0] for c in convs] == [2, 2, 2, 1, 1]
    assert sum(isinstance(m, nn.InstanceNorm2d) for m in d.modules()) == 3
    assert all(m.negative_slope == 0.2 for m in d.modules() if isinstance(m, nn.LeakyReLU))
    assert not any(isinstance(m, nn.Sigmoid) for m in d.modules())


def test_discriminator_exceptions():
    d = PatchDiscriminator(width=0.125)
    with pytest.raises(ValueError, match=r"H, W >= 24, got 16x64"):
        d(torch.rand(1, 3, 16, 64))
    with pytest.raises(ValueError, match=r"expects \(B, 3, H, W\)"):
        d(torch.rand(1, 1, 32, 32))


def test_position_disparity_input_values():
    disp = torch.rand(2, 1, 5, 7) + 0.1
    x = position_disparity_input(disp)
    assert x.shape == (2, 3, 5, 7)
    assert torch.allclose(x[:, 0, :, 0], torch.linspace(0, 1, 5).expand(2, 5))  # rows, top to bottom
    assert torch.allclose(x[:, 1, 0, :], torch.linspace(0, 1, 7).expand(2, 7))  # columns
    assert torch.allclose(x[:, 2].mean(dim=(1, 2)), torch.ones(2))
    assert torch.allclose(x[:, 2:], disp / disp.mean(dim=(2, 3), keepdim=True))


def test_lsgan_loss_known_values():
    half = torch.full((2, 1, 3, 3), 0.5)
    assert torch.allclose(lsgan_loss(half, True), torch.tensor(0.25))
    assert torch.allclose(lsgan_loss(half, False), torch.tensor(0.25))
    ones = torch.ones(1, 1, 2, 2)
    assert float(lsgan_loss(ones, True)) == 0.0 and float(lsgan_loss(ones, False)) == 1.0


def test_image_pool_fills_then_mixes():
    pool = ImagePool(size=3, seed=0)
    first = torch.arange(3.0).view(3, 1, 1, 1)
    assert torch.equal(pool.query(first), first)  # filling: returned as is
    assert len(pool) == 3
    new = torch.full((200, 1, 1, 1), 9.0)
    out = pool.query(new)
    from_pool = int((out != 9.0).sum())
    assert 0 < from_pool <= 3  # each stored item leaves at most once (it is replaced by a 9)
    assert ImagePool(size=0).query(new) is not None and torch.equal(ImagePool(size=0).query(new), new)


def test_image_pool_resume_is_exact():
    torch.manual_seed(0)
    batches = [torch.rand(2, 3, 4, 4) for _ in range(12)]
    a = ImagePool(size=4, seed=7)
    outs_a = [a.query(b) for b in batches]

    b = ImagePool(size=4, seed=7)
    for x in batches[:6]:
        b.query(x)
    buf = io.BytesIO()
    torch.save(b.state_dict(), buf)
    buf.seek(0)
    c = ImagePool(size=4, seed=123)  # a different seed: the state must override it
    c.load_state_dict(torch.load(buf, weights_only=True))
    outs_c = [c.query(x) for x in batches[6:]]
    for x, y in zip(outs_a[6:], outs_c):
        assert torch.equal(x, y)
    with pytest.raises(ValueError, match="state has size 4, this pool has size 5"):
        ImagePool(size=5).load_state_dict(b.state_dict())
