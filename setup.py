from setuptools import setup

# Metadata lives in pyproject.toml; setup.py exists for the CFFI build of the C tracker kernel.
setup(cffi_modules=["colloc/tracker/_build.py:ffibuilder"])
