"""A gRPC client: register the OMOMO largebox mesh, then stream a 100-frame forecast.

    python examples/grpc_client.py [HOST:PORT] [API_KEY]
"""

import sys

import grpc

from model.data import default_data_root, omomo
from service.grpc_gen.interdiff.v1 import interdiff_pb2 as pb
from service.grpc_gen.interdiff.v1 import interdiff_pb2_grpc as pb_grpc

target = sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1:50051"
metadata = [("authorization", f"Bearer {sys.argv[2]}")] if len(sys.argv) > 2 else []
stub = pb_grpc.InterDiffStub(grpc.insecure_channel(target))
root = default_data_root() / "omomo"
mesh = (root / "objects/largebox/largebox.obj").read_bytes()
obj = stub.RegisterObject(pb.RegisterObjectRequest(
    mesh=pb.MeshFile(data=mesh, format="obj"), name="largebox"), metadata=metadata)
print("registered", obj.object_id, obj.vertices, "vertices")
seq = omomo.load_sequence(root / "sequences/sub8_largebox_001.pt")
past = [pb.Frame(joints=seq.joints[t].flatten().tolist(),
                 object_rotation=seq.object_rotation[t].tolist(),
                 object_translation=seq.object_translation[t].tolist()) for t in range(10)]
request = pb.PredictRequest(object_id=obj.object_id, past=past, horizon=100, seed=0)
for message in stub.PredictStream(request, metadata=metadata, timeout=60):
    if message.HasField("window"):
        d = message.window.diagnostics
        print(f"window {d.index}: frames {d.first_frame}-{d.first_frame + d.frames - 1}, "
              f"corrected at {len(d.corrected_steps)} steps, reference {d.reference or '-'}, "
              f"{d.compute_seconds:.2f} s")
    else:
        print("summary:", message.summary)
