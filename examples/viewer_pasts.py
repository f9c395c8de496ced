"""Write the viewer's example pasts (``service/viewer/examples/``) from the shared OMOMO data.

    python examples/viewer_pasts.py

Each is 10 frames (a third of a second) of one take: a short excerpt of the OMOMO motions as
processed by InterAct (github.com/Sirui-Xu/InterMimic, InterAct/OMOMO), CC BY-NC-SA 4.0,
research and non-commercial use; the files carry their source and licence.
"""

import json
from pathlib import Path

from model.data import default_data_root, omomo
from model.data.examples import TAKE, past_json, pasts

OUT = Path(__file__).resolve().parents[1] / "service" / "viewer" / "examples"
SOURCE = ("OMOMO motion capture as processed by InterAct (github.com/Sirui-Xu/InterMimic, "
          "InterAct/OMOMO)")
LICENCE = "CC BY-NC-SA 4.0 (research and non-commercial use)"


def main() -> None:
    data = default_data_root()
    OUT.mkdir(parents=True, exist_ok=True)
    chosen = {f"{TAKE}, box held": pasts(data)["held"],
              f"{TAKE}, box not yet held": pasts(data)["not held"]}
    chair = omomo.load_sequence(data / "omomo/sequences/sub2_woodchair_000.pt")
    chosen["sub2_woodchair_000, frames 100-109"] = chair.slice(100, 110)
    index = []
    for i, (name, s) in enumerate(chosen.items()):
        file = f"past{i}.json"
        (OUT / file).write_text(json.dumps({
            "name": name, "object": s.object_name, "source": SOURCE, "licence": LICENCE,
            "past": {k: [[round(v, 5) for v in row] if not isinstance(row[0], list)
                         else [[round(v, 5) for v in j] for j in row] for row in val]
                     for k, val in past_json(s).items()}}, separators=(",", ":")))
        index.append({"file": file, "name": name, "object": s.object_name})
    (OUT / "index.json").write_text(json.dumps(index, indent=1))
    print(f"wrote {len(index)} pasts to {OUT}")


if __name__ == "__main__":
    main()
