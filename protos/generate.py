"""Generate the Python stubs of protos/flappy_dist/v1/*.proto into flappy_dist/proto/.

Run by `make proto`; the tests run it into a temporary folder and compare with the committed
stubs. The proto folder is mapped onto the package path so that the stubs import each other as
``flappy_dist.proto``.
"""

import argparse
import pathlib
import sys

from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parent.parent


def generate(out_dir: pathlib.Path) -> None:
    protos = sorted((ROOT / "protos/flappy_dist/v1").glob("*.proto"))
    args = [
        "grpc_tools.protoc",
        f"-Iflappy_dist/proto={ROOT / 'protos/flappy_dist/v1'}",
        f"-I{pathlib.Path(protoc.__file__).parent / '_proto'}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        *(f"flappy_dist/proto/{p.name}" for p in protos),
    ]
    if protoc.main(args) != 0:
        sys.exit("protoc failed (see above)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--out", type=pathlib.Path, default=ROOT, help="where flappy_dist/proto/ goes"
    )
    generate(parser.parse_args().out)
