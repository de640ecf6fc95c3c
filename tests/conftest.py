from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The annotation data sets beside the checkout (../shared/data); every developer and CI has them."""
    if not (SHARED_DATA / "ytvf").is_dir():
        raise FileNotFoundError(f"expected the YTVF/TNUA data at {SHARED_DATA} (see ../shared/README.md)")
    return SHARED_DATA
