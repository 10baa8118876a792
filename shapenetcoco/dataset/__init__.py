"""The on-disk format of a dataset: its layout and names, records and manifest, the OUT
folder's protocol (.partial, lock, index), readers and writers, splits, merge.
"""
