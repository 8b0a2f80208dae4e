import numpy as np
import pytest
import torch

from splatting.gaussians import (
    activate,
    check_params,
    colors_from_sh,
    covariances,
    eval_sh,
    load_ply,
    new_params,
    quat_to_rotmat,
    save_ply,
    sh_basis,
)


def random_params(n=50, degree=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = new_params(
        torch.randn(n, 3, generator=g),
        torch.rand(n, 3, generator=g),
        torch.rand(n, 3, generator=g) + 0.1,
        sh_degree=degree,
    )
    p["quats"] = torch.randn(n, 4, generator=g)
    p["shN"] = torch.randn_like(p["shN"])
    p["staticness"] = torch.randn(n, generator=g)
    return p


def test_ply_round_trip_is_exact(tmp_path):
    p = random_params()
    save_ply(p, tmp_path / "g.ply")
    q = load_ply(tmp_path / "g.ply")
    assert set(q) == set(p)
    for k in p:
        assert torch.equal(p[k].float(), q[k]), k


def test_ply_has_inria_fields(tmp_path):
    from plyfile import PlyData

    save_ply(random_params(degree=1), tmp_path / "g.ply")
    names = [prop.name for prop in PlyData.read(str(tmp_path / "g.ply"))["vertex"].properties]
    expected = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    expected += [f"f_rest_{i}" for i in range(9)]
    expected += [
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
        "staticness",
    ]
    assert names == expected


def test_ply_without_staticness_loads_as_static(tmp_path):
    from plyfile import PlyData, PlyElement

    save_ply(random_params(degree=0), tmp_path / "g.ply")
    v = PlyData.read(str(tmp_path / "g.ply"))["vertex"].data
    keep = [n for n in v.dtype.names if n != "staticness"]
    arr = np.empty(len(v), dtype=[(n, "f4") for n in keep])
    for n in keep:
        arr[n] = v[n]
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp_path / "other.ply"))
    q = load_ply(tmp_path / "other.ply")
    assert torch.all(activate(q).staticness > 0.999)


def test_ply_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="none.ply"):
        load_ply(tmp_path / "none.ply")
    (tmp_path / "bad.ply").write_bytes(b"not a ply")
    with pytest.raises(ValueError, match="bad.ply"):
        load_ply(tmp_path / "bad.ply")


def test_check_params_shapes():
    p = random_params()
    assert check_params(p) == 50
    p["scales"] = p["scales"][:, :2]
    with pytest.raises(ValueError, match="scales"):
        check_params(p)


def test_rotmat_orthonormal_and_covariance():
    q = torch.randn(10, 4, dtype=torch.float64)
    R = quat_to_rotmat(q)
    assert torch.allclose(
        R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(10, 3, 3), atol=1e-12
    )
    assert torch.allclose(torch.linalg.det(R), torch.ones(10, dtype=torch.float64))
    s = torch.rand(10, 3, dtype=torch.float64) + 0.1
    C = covariances(q, s)
    assert torch.allclose(torch.linalg.eigvalsh(C), (s**2).sort(dim=1).values, atol=1e-12)


def test_sh_degree0_is_dc_and_higher_bands_vary_with_direction():
    p = random_params(degree=3)
    c0 = colors_from_sh(p, torch.zeros(3), degree=0)
    assert torch.allclose(c0, p["sh0"][:, 0] * 0.28209479177387814 + 0.5)
    coeffs = torch.cat([p["sh0"], p["shN"]], 1)
    d = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    assert not torch.allclose(eval_sh(coeffs, d, 3), eval_sh(coeffs, -d, 3))


def test_sh_basis_is_orthonormal_on_the_sphere():
    # real SH: the integral of Y_i Y_j over the sphere is delta_ij (checks the band constants)
    d = torch.nn.functional.normalize(
        torch.randn(400_000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)),
        dim=-1,
    )
    Y = sh_basis(d, 3)
    gram = 4 * np.pi * (Y.T @ Y) / len(d)
    assert Y.shape == (len(d), 16)
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=0.02)


def test_eval_sh_is_linear_in_the_coefficients_of_the_bands_used():
    p = random_params(degree=3)
    coeffs = torch.cat([p["sh0"], p["shN"]], 1)
    d = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    for degree in range(4):
        b = (degree + 1) ** 2
        want = (sh_basis(d, degree)[:, :, None] * coeffs[:, :b]).sum(1) + 0.5
        assert torch.allclose(eval_sh(coeffs, d, degree), want, atol=1e-6)
        # coefficients of higher bands do not matter
        other = coeffs.clone()
        other[:, b:] += 1.0
        assert torch.allclose(eval_sh(other, d, degree), eval_sh(coeffs, d, degree))
        assert torch.allclose(
            colors_from_sh(p, torch.tensor([0.0, 0.0, -3.0]), degree),
            eval_sh(
                coeffs,
                torch.nn.functional.normalize(p["means"] - torch.tensor([0.0, 0.0, -3.0]), dim=-1),
                degree,
            ),
        )
