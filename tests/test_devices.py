"""ualpr.devices: one spelling of devices everywhere, one-line refusals, CUDA only when present."""

from __future__ import annotations

import pytest
import torch

from ualpr.devices import check_device, resolve_device
from ualpr.errors import ConfigError

CUDA = torch.cuda.is_available()


@pytest.mark.parametrize("spec", ["auto", "cpu", "cuda", "cuda:0", "cuda:12", " cpu "])
def test_spellings_accepted(spec: str) -> None:
    assert check_device(spec) == spec.strip()


@pytest.mark.parametrize("spec", ["", "gpu", "CUDA", "cuda:", "cuda:-1", "cuda:01", "mps:0",
                                  "cpu:0", "cuda:0 cpu", "cuda:99999", "nan"])
def test_bad_spellings_refused_on_one_line(spec: str) -> None:
    with pytest.raises(ConfigError, match="use auto, cpu, cuda or cuda:N") as err:
        check_device(spec)
    assert "\n" not in str(err.value)


def test_cpu_and_auto() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if CUDA else "cpu")


@pytest.mark.skipif(CUDA, reason="checks the refusal on a machine without CUDA")
@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_refused_without_a_gpu(spec: str) -> None:
    with pytest.raises(ConfigError, match="no CUDA device is available") as err:
        resolve_device(spec)
    assert "\n" not in str(err.value)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_cuda_devices_resolve_and_missing_index_refused() -> None:
    count = torch.cuda.device_count()
    assert resolve_device("cuda") == torch.device("cuda", 0)
    assert resolve_device("cuda", local_rank=count) == torch.device("cuda", 0)
    assert resolve_device(f"cuda:{count - 1}") == torch.device("cuda", count - 1)
    with pytest.raises(ConfigError, match=f"has {count} CUDA"):
        resolve_device(f"cuda:{count}")
