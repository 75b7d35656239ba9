import numpy as np
import pytest
import torch

from rede.geometry import NeighbourIndex, nearest_neighbors


def _brute(q, r, k):
    d = np.linalg.norm(q[:, :, None] - r[:, None], axis=-1)
    return np.sort(d, -1)[..., :k]


@pytest.mark.parametrize("k", [1, 3])
def test_kdtree_and_cdist_find_the_same_neighbours(k):
    g = torch.Generator().manual_seed(0)
    refs, queries = torch.rand(3, 200, 3, generator=g, dtype=torch.float64), \
        torch.rand(3, 50, 3, generator=g, dtype=torch.float64)
    want = _brute(queries.numpy(), refs.numpy(), k)
    for backend in ("kdtree", "cdist"):
        d, i = NeighbourIndex(refs, backend, chunk_elements=1000).query(queries, k=k)
        assert d.shape == i.shape == ((3, 50) if k == 1 else (3, 50, k))
        assert np.allclose(d.numpy().reshape(want.shape), want)
        picked = torch.gather(refs, 1, i.reshape(3, -1, 1).expand(-1, -1, 3)).reshape(*i.shape, 3)
        assert np.allclose((picked - queries.reshape(3, 50, *([1] * (k > 1)), 3)).norm(dim=-1), d)


def test_rows_bound_and_ragged_references():
    refs = [np.zeros((1, 3)), np.array([[1.0, 0, 0], [2.0, 0, 0]])]
    index = NeighbourIndex(refs)
    assert index.backend == "kdtree" and index.data(1).shape == (2, 3)
    q = torch.tensor([[[1.9, 0.0, 0.0], [5.0, 0.0, 0.0]]], dtype=torch.float64)
    d, i = index.query(q, rows=[1], bound=1.0)
    assert i.tolist() == [[1, 1]]                     # beyond the bound: a valid (clipped) index
    assert d[0, 0] == pytest.approx(0.1) and torch.isinf(d[0, 1])
    with pytest.raises(ValueError, match="cdist"):
        NeighbourIndex(refs, "cdist")
    with pytest.raises(ValueError, match="backend"):
        NeighbourIndex(torch.zeros(1, 2, 3), "faiss")


def test_nearest_neighbors_distance_is_differentiable():
    q = torch.tensor([[[0.0, 0.0, 1.0]]], requires_grad=True)
    r = torch.tensor([[[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]]], requires_grad=True)
    d, i = nearest_neighbors(q, r)
    d.sum().backward()
    assert i.item() == 0 and d.item() == pytest.approx(1.0)
    assert q.grad.tolist() == [[[0.0, 0.0, 1.0]]] and r.grad[0, 1].abs().sum() == 0
