"""Suite-wide settings: one torch thread per test.

The models in the tests are small; on a 2-core machine one thread is faster than two, and
closing a TorchRL batched env raises torch's thread count behind the test's back
(``BatchedEnvBase.close``), so the count is set again before every test.
"""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
