"""``textdreamer data check``: validate a dataset root and print what it holds.

Checks, in order (the first problem stops the check as one DataError line naming the file and key):

1. connectivity: every scan of ``scans.txt`` has a well-formed graph (``DatasetRoot.graph``).
2. annotations: every ``{dataset}_{split}.json`` parses and each path's viewpoints and steps exist on
   its scan's graph (``DatasetRoot.episodes``).
3. objects (if ``objects/REVERIE_BBoxes.json`` exists): parses; one entry per included viewpoint and
   no other; each entry well formed (``ViewText.viewpoint_objects``).
4. captions (if the LangNav captions folder exists): one file per scan. The files are large (118 MB of
   JSON on the real data), so by default only their presence is checked; with ``captions=True``
   (``--captions``) each is parsed and every view of every included viewpoint is validated.
5. features: the named feature files (default: all of the root's) hold a [36, dim] array for every
   included viewpoint (``FeatureFile.validate``).
"""

from __future__ import annotations

from collections.abc import Callable

from ..errors import DataError
from .connectivity import NUM_VIEWS
from .features import FeatureFile, root_keys
from .root import DatasetRoot
from .views import ViewText, object_name


def check_root(
    root: DatasetRoot, features: list[str] | None = None, captions: bool = False, say: Callable[[str], None] = print
) -> None:
    """Validate ``root``, reporting counts line by line through ``say``; raise DataError on the first problem."""
    say(f"root {root.path}")
    # 1. graphs
    scans = root.scans
    if not scans:
        raise DataError(root.path / "connectivity", None, "no scans (scans.txt empty and no *_connectivity.json)")
    graphs = {s: root.graph(s) for s in scans}
    say(
        f"connectivity: {len(scans)} scans, {sum(g.num_nodes for g in graphs.values())} viewpoints, "
        f"{sum(g.num_edges for g in graphs.values())} edges"
    )
    keys = root_keys(root)

    # 2. annotations
    datasets = root.datasets()
    if not datasets:
        say("annotations: none")
    for ds, splits in datasets.items():
        for split in splits:
            eps = root.episodes(ds, split)
            vps = {(e.scan, v) for e in eps for v in e.path}
            say(
                f"{ds} {split}: {len({e.scan for e in eps})} scans, {len(vps)} viewpoints, "
                f"{len({e.path_id for e in eps})} paths, {len(eps)} instructions"
            )

    vt = ViewText(root, cache_scans=1)
    # 3. objects
    if root.bboxes_file.exists():  # (a directory there is read, and named as one)
        bboxes = root.bboxes
        known = set(keys)
        for key in bboxes:
            if key not in known:
                raise DataError(root.bboxes_file, key, "not an included viewpoint of any scan")
        visible = 0
        for scan, g in graphs.items():
            for vp in g.viewpoints:
                visible += any(vt.viewpoint_objects(scan, vp))  # validates the entry
        names = {object_name(o["name"]) for entry in bboxes.values() for o in entry.values()}
        say(
            f"objects: {len(bboxes)} viewpoints, {sum(map(bool, bboxes.values()))} with objects, "
            f"{visible} with a visible object, {len(names)} names"
        )
    else:
        say("objects: none")

    # 4. captions
    cap_dir = root.captions_file(scans[0]).parent
    if cap_dir.is_dir():
        for scan in scans:
            f = root.captions_file(scan)
            if not f.exists():  # (a directory there is read when parsed, and named as one)
                raise DataError(f, scan, "captions file not found")
        if captions:
            n_views, n_dense, distinct = 0, 0, set()
            for scan, g in graphs.items():
                for vp in g.viewpoints:
                    for ix in range(NUM_VIEWS):
                        distinct.add(vt.global_caption(scan, vp, ix))
                        n_dense += len(vt.dense_captions(scan, vp, ix))
                        n_views += 1
            say(
                f"captions: {len(scans)} files, {n_views} views, {len(distinct)} distinct global captions, "
                f"{n_dense} dense captions"
            )
        else:
            say(f"captions: {len(scans)} files present (contents not parsed; pass --captions to validate them)")
    else:
        say("captions: none")

    # 5. features
    files = [root.feature_file(n) for n in features] if features else root.feature_files()
    if not files:
        say("features: none")
    for path in files:
        with FeatureFile(path) as ff:
            ff.validate(keys)
            say(f"features {ff.name} ({path}): {len(ff)} keys, dim {ff.dim}")
    say("ok")
