"""Write a prediction request built from the shared OMOMO data (nothing is copied here).

    python examples/make_request.py OBJECT_ID > request.json

The past is the first 10 frames of ``sub8_largebox_001`` (a val sequence) of the OMOMO data
as processed by InterAct, CC BY-NC-SA 4.0 (research and non-commercial use).
"""

import json
import sys

from model.data import default_data_root, omomo

seq = omomo.load_sequence(default_data_root() / "omomo/sequences/sub8_largebox_001.pt")
past = seq.slice(0, 10)
json.dump({"object_id": sys.argv[1] if len(sys.argv) > 1 else "OBJECT_ID",
           "past": {"joints": past.joints.tolist(),
                    "object_rotation": past.object_rotation.tolist(),
                    "object_translation": past.object_translation.tolist()},
           "horizon": 100, "samples": 2, "seed": 0}, sys.stdout)
