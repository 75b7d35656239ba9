import subprocess
import sys
import textwrap

import pytest

from rede.core.memory import MAX_MMAP_THRESHOLD, keep_freed_memory

# A few conv steps of forward and backward, as training runs them; prints the minor page
# faults per step after a warm-up, with or without keep_freed_memory() first.
_STEPS = textwrap.dedent("""
    import resource, sys, torch
    from rede.core.memory import keep_freed_memory
    if sys.argv[1] == "keep" and not keep_freed_memory():
        print("unsupported"); sys.exit(0)
    torch.manual_seed(0); torch.set_num_threads(2)
    net = torch.nn.Sequential(
        torch.nn.Conv2d(3, 16, 3, 2, 1), torch.nn.BatchNorm2d(16), torch.nn.ReLU(),
        torch.nn.Conv2d(16, 32, 3, 2, 1), torch.nn.ReLU(), torch.nn.Flatten(),
        torch.nn.Linear(32 * 24 * 24, 10))
    x = torch.randn(16, 3, 96, 96)
    def step():
        net.zero_grad(); net(x).square().sum().backward()
    for _ in range(5): step()
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20): step()
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 20)
""")


def _faults_per_step(mode: str) -> str:
    out = subprocess.run([sys.executable, "-c", _STEPS, mode], capture_output=True, text=True,
                         check=True, env={"OMP_NUM_THREADS": "1", "PATH": ""})
    return out.stdout.strip()


def test_freed_memory_kept_spares_the_page_faults_of_each_step():
    """Each training-like step page-faults fresh memory under glibc's defaults (about 1700
    faults here) and almost none once freed memory is kept for reuse."""
    kept = _faults_per_step("keep")
    if kept == "unsupported":
        pytest.skip("this C library has no mallopt thresholds")
    default = float(_faults_per_step("default"))
    assert default > 200, default            # the effect is there to remove
    assert float(kept) < 0.1 * default, (kept, default)


def test_thresholds_are_checked():
    with pytest.raises(ValueError, match="mmap_threshold"):
        keep_freed_memory(mmap_threshold=MAX_MMAP_THRESHOLD + 1)
    with pytest.raises(ValueError, match="mmap_threshold"):
        keep_freed_memory(mmap_threshold=0)
    with pytest.raises(ValueError, match="trim_threshold"):
        keep_freed_memory(trim_threshold=2 ** 31)
