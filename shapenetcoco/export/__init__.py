"""``shapenetcoco export OUT DEST --format webdataset|parquet|xnocs``: a dataset as shards for
training, files for the Hugging Face Hub, or the original X-NOCS layout (docs/reading.md).

Modules: ``common`` (the views in order, shard sizes, sample keys, DEST and its record),
``webdataset``, ``parquet`` (needs pyarrow: the ``[export]`` extra), ``xnocs``, ``cli`` (the
command). Every export streams view by view in constant memory through the reading API
(``dataset/reader.py``, each file held to its manifest sha256), counts what it wrote by
reading it back, and writes DEST as ``dataset/writer.py`` writes every output.
"""
