"""Generate the gRPC Python code from ``proto/``: ``python -m service.protogen``.

The generated modules are committed twice, for the service (``service/grpc_gen``) and for the
client package (``client/interdiff_client/grpc_gen``, which must not import the service); a
test regenerates them into a temporary folder and fails when a committed copy is stale.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROTO = Path("interdiff/v1/interdiff.proto")


# Where each copy lives and the package its imports name.
TARGETS = {"service.grpc_gen": ROOT / "service" / "grpc_gen",
           "interdiff_client.grpc_gen": ROOT / "client" / "interdiff_client" / "grpc_gen"}


def generate(out: Path, package: str = "service.grpc_gen") -> None:
    from grpc_tools import protoc

    out.mkdir(parents=True, exist_ok=True)
    import grpc_tools

    include = Path(grpc_tools.__file__).parent / "_proto"
    code = protoc.main(["protoc", f"-I{ROOT / 'proto'}", f"-I{include}",
                        f"--python_out={out}", f"--pyi_out={out}", f"--grpc_python_out={out}",
                        str(PROTO)])
    if code != 0:
        raise RuntimeError(f"protoc failed with {code}")
    # Generated imports are absolute ("from interdiff.v1 import ..."); make them package-local.
    grpc_file = out / "interdiff/v1/interdiff_pb2_grpc.py"
    text = grpc_file.read_text().replace("from interdiff.v1 import interdiff_pb2",
                                         f"from {package}.interdiff.v1 import interdiff_pb2")
    grpc_file.write_text(text)
    for d in (out, out / "interdiff", out / "interdiff/v1"):
        (d / "__init__.py").touch()


if __name__ == "__main__":
    if len(sys.argv) > 1:
        generate(Path(sys.argv[1]))
    else:
        for package, folder in TARGETS.items():
            generate(folder, package)
