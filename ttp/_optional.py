"""Optional dependencies: import one where a single code path needs it, or say which extra
installs it.

The core install (``pip install ttp``) holds what every layer needs; a package that only one
feature uses is an extra (``pip install "ttp[theseus]"``), imported where that feature runs.
"""

import importlib
from types import ModuleType

# module name -> (the extra that installs it, the distribution pip installs)
EXTRAS = {
    "theseus": ("theseus", "theseus-ai"),
    "cv2": ("images", "opencv-python-headless"),
    "matplotlib": ("examples", "matplotlib"),
}


def require(module: str, feature: str) -> ModuleType:
    """Import ``module`` or raise an ``ImportError`` that names the extra installing it.

    Args:
        module: a key of ``EXTRAS`` (``"theseus"``, ``"cv2"``, ``"matplotlib"``).
        feature: what needs it, for the message (``'backend="theseus"'``).

    Raises:
        ImportError: the module is not installed; the message says ``pip install "ttp[extra]"``.
    """
    extra, distribution = EXTRAS[module]
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ImportError(
            f"{feature} needs {distribution}, which is not installed: "
            f'pip install "ttp[{extra}]" (or pip install {distribution})'
        ) from error
