"""What an HDF5 file from someone else may not contain before this project reads it.

An episode log comes from a robot, and a robot token can be stolen: the server must read
every uploaded log as hostile. HDF5 can make a read of "this file" a read of another one:

- an **external link** names an object in another file (``../../42/1/episodes.hdf5``: an
  other user's job), and a **soft link** names another path, so a reader that looks up
  ``observations`` gets whatever the link points at;
- a dataset with **external storage** keeps its raw bytes in other files, any path the
  reading process may open (a server's ``secrets.env`` read as ``observations``);
- a **virtual dataset** maps its elements onto datasets of other files;
- a **filter** runs code on every chunk read; libhdf5 loads unknown filters as plug-ins
  from ``HDF5_PLUGIN_PATH``.

:func:`refusals` walks the file without following a single link and without reading any
data, and names every such thing it finds; the caller refuses the file when there is one.
Which paths, dtypes and shapes are allowed is the caller's (the episode log's schema,
``episode_log.check_log_file``).
"""

from __future__ import annotations

from collections.abc import Iterator

import h5py

#: the only filters an episode log is written with: gzip (deflate) and byte shuffle
ALLOWED_FILTERS = {h5py.h5z.FILTER_DEFLATE: "deflate", h5py.h5z.FILTER_SHUFFLE: "shuffle"}


def objects(f: h5py.File) -> Iterator[tuple[str, h5py.Group | h5py.Dataset]]:
    """Every object reachable by hard links, as (path, object), groups before their
    members. Call only after :func:`refusals` found nothing: a soft or external link
    would be followed here."""
    stack: list[tuple[str, h5py.Group]] = [("", f)]
    while stack:
        prefix, group = stack.pop()
        for name in group:
            path = f"{prefix}{name}"
            item = group[name]
            yield path, item
            if isinstance(item, h5py.Group):
                stack.append((f"{path}/", item))


def _dataset_refusals(path: str, dataset: h5py.Dataset) -> list[str]:
    found = []
    if dataset.is_virtual:
        found.append(f"{path} is a virtual dataset (its data is in other files)")
    if dataset.external:
        found.append(f"{path} keeps its data in external files")
    plist = dataset.id.get_create_plist()
    for k in range(plist.get_nfilters()):
        code = plist.get_filter(k)[0]
        if code not in ALLOWED_FILTERS:
            found.append(
                f"{path} is written with filter {code}; only "
                f"{', '.join(ALLOWED_FILTERS.values())} are read"
            )
    return found


def refusals(f: h5py.File) -> list[str]:
    """What in ``f`` makes reading it read something else, one line each (empty: none)."""
    found: list[str] = []
    stack: list[tuple[str, h5py.Group]] = [("", f)]
    while stack:
        prefix, group = stack.pop()
        for name in group:
            path = f"{prefix}{name}"
            link = group.get(name, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                found.append(f"{path} is an external link (to {link.filename!r})")
                continue
            if isinstance(link, h5py.SoftLink):
                found.append(f"{path} is a soft link (to {link.path!r})")
                continue
            item = group.get(name)
            if isinstance(item, h5py.Group):
                stack.append((f"{path}/", item))
            elif isinstance(item, h5py.Dataset):
                found += _dataset_refusals(path, item)
            else:
                found.append(f"{path} is a {type(item).__name__}, not a group or dataset")
    return found
