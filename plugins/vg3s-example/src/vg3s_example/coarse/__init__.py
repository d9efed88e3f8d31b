"""``data=example_coarse`` as one folder, laid out as vg3s's own formats (``vg3s.data.formats.<name>``):

* ``labels.py``: the label set and the lookup from the labels it is made from;
* ``reader.py``: the datasets and their builder (imported only when the dataset is built);
* ``config.py``: the plugin's config (torch-free; what the entry point names).

A format that writes its own files adds a ``writer.py``; this one reads what vg3s's synthetic writer wrote.
"""
