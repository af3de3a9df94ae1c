"""``dvs markers``: printable ArUco markers at true size (PDF or PNG).

    dvs markers --ids 0-3 --size METRES --out F.pdf|F.png [--dpi 300] [--page A4|letter]
                [--dictionary DICT_4X4_50] [--json]

The black square of each marker is METRES wide on paper printed at 100 % (no "fit to page"); measure one
after printing and give that size to ``dvs export --marker-size``. See ``durablevs.vision.markers.save_marker_sheet``.
"""

from __future__ import annotations

import os

from durablevs.cli.common import check_out_dir
from durablevs.core.errors import DVSError


def register(sub) -> None:
    p = sub.add_parser(
        "markers", help="printable ArUco markers at true size (PDF or PNG)", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--ids", required=True, help="marker ids: 0-3, or 0,2,5-7")
    p.add_argument(
        "--size", type=float, required=True, metavar="METRES", help="side of the black square in metres (e.g. 0.04)"
    )
    p.add_argument("--out", required=True, help="output file, .pdf (needs matplotlib) or .png")
    p.add_argument("--dpi", type=float, default=300, help="PNG resolution (default 300)")
    p.add_argument("--page", default="A4", help="A4 (default) or letter")
    p.add_argument(
        "--dictionary", default="DICT_4X4_50", help="ArUco dictionary (default DICT_4X4_50, as the cells use)"
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_markers, uses_torch=False)


def cmd_markers(a) -> int:
    from durablevs.cli.common import emit_json
    from durablevs.vision.markers import DEFAULT_DICTIONARY, parse_ids, save_marker_sheet, sheet_layout

    assert DEFAULT_DICTIONARY == "DICT_4X4_50", "keep the --dictionary default in step with vision.markers"
    if os.path.splitext(a.out)[1].lower() not in (".pdf", ".png"):
        raise DVSError(f"--out {a.out}: expected a .pdf or .png file name")
    check_out_dir(a.out)
    ids = parse_ids(a.ids)
    files = save_marker_sheet(a.out, ids, a.size, dpi=a.dpi, page=a.page, dictionary=a.dictionary)
    pages = sheet_layout(len(ids), a.size, a.page)[-1][0] + 1
    if a.json:
        emit_json(
            {
                "out": files,
                "ids": ids,
                "size_m": a.size,
                "pages": pages,
                "page": a.page,
                "dictionary": a.dictionary,
                "dpi": a.dpi if a.out.lower().endswith(".png") else None,
            }
        )
    else:
        print(
            f"wrote {', '.join(files)}: {len(ids)} markers ({a.dictionary}), black square {a.size * 1000:.1f} mm, "
            f"{pages} {a.page} page{'s' if pages > 1 else ''}; print at 100 % and measure one"
        )
    return 0
