"""Write the small intersphinx inventories the docs use, so the build needs no network.

Sphinx's intersphinx normally downloads ``objects.inv`` from each project's site. The docs
build must work offline, so this script writes, for Python, PyTorch and NumPy, an inventory
holding only the external names the ttp docs reference, each mapped to its real public page
(relative to the base URLs in ``docs/conf.py``). The generated ``*.inv`` files are committed;
run this script again after adding a name::

    .venv/bin/python docs/_inventories/make_inventories.py

The format is Sphinx inventory version 2: four header lines, then zlib-compressed lines
``name domain:role priority uri dispname`` (``-`` as ``dispname`` stands for ``name``). In the
tables below, ``$`` in a uri stands for the name; it is expanded here, since Sphinx expands it
only at the end of a uri. Each file is read back with
:class:`sphinx.util.inventory.InventoryFile` to check it.
"""

from __future__ import annotations

import zlib
from pathlib import Path

HERE = Path(__file__).resolve().parent

# project -> (display name, version, base URL, [(name, domain:role, relative uri), ...])
_BUILTIN_CLASSES = {
    "bool": "library/functions.html#bool",
    "dict": "library/stdtypes.html#dict",
    "float": "library/functions.html#float",
    "int": "library/functions.html#int",
    "list": "library/stdtypes.html#list",
    "object": "library/functions.html#object",
    "slice": "library/functions.html#slice",
    "str": "library/stdtypes.html#str",
    "tuple": "library/stdtypes.html#tuple",
    "type": "library/functions.html#type",
}
_EXCEPTIONS = (
    "Exception",
    "FileNotFoundError",
    "IndexError",
    "KeyError",
    "NotImplementedError",
    "RuntimeError",
    "TypeError",
    "ValueError",
)
_ABCS = ("Callable", "Iterable", "Iterator", "Mapping", "MutableMapping", "Sequence")

PYTHON = [
    *((name, "py:class", uri) for name, uri in _BUILTIN_CLASSES.items()),
    *((name, "py:exception", f"library/exceptions.html#{name}") for name in _EXCEPTIONS),
    *((f"collections.abc.{name}", "py:class", "library/collections.abc.html#$") for name in _ABCS),
    ("None", "py:data", "library/constants.html#None"),
    ("Ellipsis", "py:data", "library/constants.html#Ellipsis"),
    ("NotImplemented", "py:data", "library/constants.html#NotImplemented"),
    ("collections.abc", "py:module", "library/collections.abc.html#module-collections.abc"),
    ("dataclasses", "py:module", "library/dataclasses.html#module-dataclasses"),
    ("dataclasses.dataclass", "py:function", "library/dataclasses.html#$"),
    ("dataclasses.field", "py:function", "library/dataclasses.html#$"),
    ("json", "py:module", "library/json.html#module-json"),
    ("json.load", "py:function", "library/json.html#$"),
    ("os", "py:module", "library/os.html#module-os"),
    ("os.PathLike", "py:class", "library/os.html#$"),
    ("os.fspath", "py:function", "library/os.html#$"),
    ("pathlib.Path", "py:class", "library/pathlib.html#$"),
    # type(Ellipsis) in an annotation evaluates to types.EllipsisType; Python documents it as
    # data, but annotations refer to it as a class, so it is listed under py:class here.
    ("types.EllipsisType", "py:class", "library/types.html#$"),
    ("typing", "py:module", "library/typing.html#module-typing"),
    ("typing.Any", "py:data", "library/typing.html#$"),
    ("typing.NamedTuple", "py:class", "library/typing.html#$"),
    ("typing.Optional", "py:data", "library/typing.html#$"),
    ("typing.Union", "py:data", "library/typing.html#$"),
]

TORCH = [
    ("torch", "py:module", "torch.html#module-torch"),
    ("torch.Generator", "py:class", "generated/torch.Generator.html#$"),
    # torch.Generator is defined in torch._C, the name autodoc finds in evaluated annotations.
    ("torch._C.Generator", "py:class", "generated/torch.Generator.html#torch.Generator"),
    ("torch.Size", "py:class", "size.html#$"),
    ("torch.Tensor", "py:class", "tensors.html#$"),
    ("torch.Tensor.detach", "py:method", "generated/torch.Tensor.detach.html#$"),
    ("torch.Tensor.to", "py:method", "generated/torch.Tensor.to.html#$"),
    ("torch.autograd.Function", "py:class", "autograd.html#$"),
    # Defined in torch.autograd.function (the name autodoc finds in a subclass's bases) and
    # re-exported from torch.autograd; both spellings point at the same anchor.
    ("torch.autograd.function.Function", "py:class", "autograd.html#torch.autograd.Function"),
    # The functions live in the module torch.autograd.gradcheck and are re-exported from
    # torch.autograd; both spellings point at the same page.
    (
        "torch.autograd.gradcheck",
        "py:function",
        "generated/torch.autograd.gradcheck.gradcheck.html#torch.autograd.gradcheck.gradcheck",
    ),
    ("torch.autograd.gradcheck.gradcheck", "py:function", "generated/$.html#$"),
    (
        "torch.autograd.gradgradcheck",
        "py:function",
        "generated/torch.autograd.gradcheck.gradgradcheck.html"
        "#torch.autograd.gradcheck.gradgradcheck",
    ),
    ("torch.autograd.gradcheck.gradgradcheck", "py:function", "generated/$.html#$"),
    ("torch.device", "py:class", "tensor_attributes.html#$"),
    ("torch.dtype", "py:class", "tensor_attributes.html#$"),
    # PyTorch documents finfo as torch.torch.finfo (its anchor on the live page).
    ("torch.finfo", "py:class", "type_info.html#torch.torch.finfo"),
    ("torch.get_default_dtype", "py:function", "generated/$.html#$"),
    ("torch.nn.Module", "py:class", "generated/$.html#$"),
    ("torch.nn.Module.forward", "py:method", "generated/torch.nn.Module.html#$"),
    # nn.Module is defined in torch.nn.modules.module, the name autodoc's "Bases:" line (and an
    # evaluated annotation) uses; it points at the torch.nn.Module page.
    (
        "torch.nn.modules.module.Module",
        "py:class",
        "generated/torch.nn.Module.html#torch.nn.Module",
    ),
    ("torch.nn.functional.grid_sample", "py:function", "generated/$.html#$"),
    ("torch.nn.functional.binary_cross_entropy", "py:function", "generated/$.html#$"),
    ("torch.sparse_coo_tensor", "py:function", "generated/$.html#$"),
    ("torch.utils.data.Dataset", "py:class", "data.html#$"),
    ("torch.utils.data.DistributedSampler", "py:class", "data.html#$"),
    ("torch.nn.parallel.DistributedDataParallel", "py:class", "generated/$.html#$"),
    ("torch.nn.SyncBatchNorm", "py:class", "generated/$.html#$"),
    # Dataset is defined in torch.utils.data.dataset, the name of autodoc's "Bases:" line
    ("torch.utils.data.dataset.Dataset", "py:class", "data.html#torch.utils.data.Dataset"),
]

NUMPY = [
    ("numpy", "py:module", "reference/index.html#module-numpy"),
    ("numpy.ndarray", "py:class", "reference/generated/$.html#$"),
]

INVENTORIES = {
    "python": ("Python", "3", PYTHON),
    "torch": ("PyTorch", "stable", TORCH),
    "numpy": ("NumPy", "stable", NUMPY),
}


def inventory_bytes(project: str, version: str, entries: list[tuple[str, str, str]]) -> bytes:
    """The bytes of a version-2 ``objects.inv`` holding ``entries`` (name, domain:role, uri)."""
    header = (
        "# Sphinx inventory version 2\n"
        f"# Project: {project}\n"
        f"# Version: {version}\n"
        "# The remainder of this file is compressed using zlib.\n"
    ).encode()
    lines = "".join(
        f"{name} {role} 1 {uri.replace('$', name)} -\n" for name, role, uri in sorted(entries)
    )
    return header + zlib.compress(lines.encode(), 9)


def check(path: Path, entries: list[tuple[str, str, str]]) -> None:
    """Read ``path`` back with Sphinx and check that every entry is there."""
    from sphinx.util.inventory import InventoryFile

    base = "https://example.invalid/"
    inventory = InventoryFile.loads(path.read_bytes(), uri=base)
    for name, role, uri in entries:
        if (role, name) not in inventory or inventory[role, name].uri != base + uri.replace(
            "$", name
        ):
            raise RuntimeError(f"{path.name}: {role} {name} did not round-trip")


def main() -> None:
    for key, (project, version, entries) in INVENTORIES.items():
        path = HERE / f"{key}.inv"
        path.write_bytes(inventory_bytes(project, version, entries))
        check(path, entries)
        print(f"wrote {path} ({len(entries)} names)")


if __name__ == "__main__":
    main()
