import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _generate_dialect() -> None:
    """Generate colloc/mavlink/generated/colloc.py from colloc.xml with pymavlink's mavgen."""
    sys.path.insert(0, str(ROOT))
    try:
        from colloc.mavlink import dialect

        out = ROOT / "colloc" / "mavlink" / "generated"
        if not dialect._is_fresh(out):
            dialect.generate_python(out)
    except ImportError as exc:
        # pymavlink absent from an isolated build env: colloc.mavlink.dialect.load()
        # generates the module on first use instead
        print(f"colloc: MAVLink dialect not generated at build time ({exc})", file=sys.stderr)
    finally:
        sys.path.pop(0)


class BuildPyWithDialect(build_py):
    def run(self):
        _generate_dialect()
        super().run()


# The generated package must exist before setuptools discovers packages.
_generate_dialect()

# Metadata lives in pyproject.toml; setup.py exists for the CFFI build of the C tracker kernel
# and the MAVLink dialect generation.
setup(
    cffi_modules=["colloc/tracker/_build.py:ffibuilder"],
    cmdclass={"build_py": BuildPyWithDialect},
)
