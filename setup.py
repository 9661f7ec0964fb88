"""The build of nbv (its metadata are in pyproject.toml): the Hydra configs ship with the package.

``conf/`` stays the top-level folder users edit in a checkout (where nbv reads it directly, an
editable install included); a built wheel carries a copy of it as ``nbv/conf``, which an
installed nbv reads instead (:mod:`nbv.configs`)."""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

CONF = Path(__file__).resolve().parent / "conf"


class BuildPyWithConf(build_py):
    """``build_py`` that also copies ``conf/`` (every file, the layout kept) to ``nbv/conf``."""

    def conf_files(self):
        if getattr(self, "editable_mode", False):    # editable: nbv reads the checkout's conf/
            return []
        if not (CONF / "config.yaml").is_file():
            raise RuntimeError(f"{CONF / 'config.yaml'} is missing: the Hydra configs ship with "
                               "nbv (an sdist carries conf/: MANIFEST.in)")
        return [p for p in sorted(CONF.rglob("*")) if p.is_file() and "__pycache__" not in p.parts]

    def run(self):
        super().run()
        for p in self.conf_files():
            dst = Path(self.build_lib, "nbv", "conf", p.relative_to(CONF))
            self.mkpath(str(dst.parent))
            self.copy_file(str(p), str(dst), preserve_mode=False)

    def get_outputs(self, include_bytecode=True):
        return [*super().get_outputs(include_bytecode),
                *(str(Path(self.build_lib, "nbv", "conf", p.relative_to(CONF)))
                  for p in self.conf_files())]


setup(cmdclass={"build_py": BuildPyWithConf})
