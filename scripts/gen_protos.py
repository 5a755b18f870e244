"""Regenerates replay_server/proto/ from protos/ (`--check`: only compare).

protoc names generated modules after the .proto path (`replay.v1`), which is
not an importable package here, so the stubs' one cross-import is rewritten to
`replay_server.proto`.
"""

import argparse
import pathlib
import sys
import tempfile

from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parents[1]
PROTO = "replay/v1/replay.proto"
OUT = ROOT / "replay_server" / "proto"
FILES = ("replay_pb2.py", "replay_pb2.pyi", "replay_pb2_grpc.py")


def generate() -> dict[str, str]:
    with tempfile.TemporaryDirectory() as tmp:
        args = ["protoc", f"-I{ROOT / 'protos'}", f"--python_out={tmp}",
                f"--pyi_out={tmp}", f"--grpc_python_out={tmp}", PROTO]
        if protoc.main(args) != 0:
            sys.exit("protoc failed")
        gen = pathlib.Path(tmp) / "replay" / "v1"
        return {name: (gen / name).read_text().replace(
            "from replay.v1 import", "from replay_server.proto import") for name in FILES}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--check", action="store_true", help="fail if the stubs are stale")
    check = parser.parse_args().check
    stale = []
    for name, text in generate().items():
        path = OUT / name
        if check:
            if not path.exists() or path.read_text() != text:
                stale.append(name)
        else:
            path.write_text(text)
    if stale:
        sys.exit(f"stale generated stubs: {', '.join(stale)}; run python scripts/gen_protos.py")


if __name__ == "__main__":
    main()
