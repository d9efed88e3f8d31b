"""Conformance kit for plugin authors.

Run these from your plugin's tests (vg3s's own suite runs them over every discovered plugin)::

    from vg3s.testing import check_adapter, check_dataset, check_vfm, plugin_config

    def test_my_vfm():
        check_vfm(lambda: MyVFM(variant="tiny"))

    def test_my_adapter():
        check_adapter(lambda spec, dim: MyAdapter(spec, dim), spec=small_spec())

    def test_my_dataset(tmp_path):
        check_dataset(MyDataConfig.conformance_config(tmp_path))

Each check builds the module twice through the factory (for the state-dict round trip), runs a
tiny forward on random input and raises :class:`ConformanceError` (an ``AssertionError``) naming the check that
failed, what it fed the plugin, what it expected and what came back; an exception the plugin raises is reported
the same way, as the failure of the check that called it (the plugin's traceback chained below).

One module per checker (:mod:`.vfm`, :mod:`.adapter`, :mod:`.dataset`), the reporting they share in
:mod:`.report`; import the names from here.
"""

from .adapter import check_adapter, random_tokens, small_spec
from .dataset import check_dataset
from .plugins import plugin_config
from .report import ConformanceError
from .vfm import check_vfm, random_images

__all__ = ["check_vfm", "check_adapter", "check_dataset", "plugin_config", "small_spec", "random_tokens",
           "random_images", "ConformanceError"]
