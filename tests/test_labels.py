import numpy as np
import pytest

from models import labels as L


def test_class_layout_is_the_contract():
    assert L.HEADS == ("bow", "string", "finger", "position")
    assert [L.N_CLASSES[h] for h in L.HEADS] == [3, 5, 6, 13]
    assert L.ONEHOT_DIM == 27
    assert [L.CLASSES[h][-1] for h in L.HEADS] == ["none"] * 4
    assert L.CLASSES["string"][:4] == ("E", "A", "D", "G")
    assert (L.UP, L.DOWN) == (0, 1)


def test_onehot_round_trip_and_authors_order():
    rng = np.random.default_rng(0)
    lab = np.stack([rng.integers(0, L.N_CLASSES[h], 50) for h in L.HEADS], axis=1)
    oh = L.to_onehot(lab)
    assert oh.shape == (50, 27) and np.all(oh.sum(1) == 4)
    np.testing.assert_array_equal(L.from_onehot(oh), lab)
    auth = L.to_authors_onehot(lab)
    assert auth.shape == (27, 50)
    np.testing.assert_array_equal(L.from_authors_onehot(auth), lab)
    # authors' order: string (5), finger (6), position (13), bow (3)
    row = np.array([[L.DOWN, L.G, 3, 4]])
    a = L.to_authors_onehot(row)[:, 0]
    assert a[L.G] == 1 and a[5 + 3] == 1 and a[11 + 4] == 1 and a[24 + L.DOWN] == 1
    assert a.sum() == 4


def test_bad_codes_refused():
    with pytest.raises(L.LabelError, match="string"):
        L.check_labels(np.array([[0, 5, 0, 0]]))
    with pytest.raises(L.LabelError, match="shape"):
        L.check_labels(np.zeros((3, 3)))
    with pytest.raises(L.LabelError, match="27"):
        L.from_authors_onehot(np.zeros((26, 4)))


def test_names():
    expected = {"bow": "down", "string": "G", "finger": "open", "position": "3"}
    assert L.names(np.array([1, 3, 0, 2])) == expected
