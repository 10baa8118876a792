"""PyTorch reference model of the X-NOCS paper (optional extra: ``pip install -e '.[model]'``).

Modules: ``data`` (datasets over the data contract), ``nets`` (SegNet with skip
connections and the permutation-equivariant multi-view network), ``losses``
(mask + L2 and plain L2), ``train``, ``evaluate`` (Chamfer of view unions,
Table 2; cameras from predicted maps by ``geometry.dlt``), ``predict``, ``cli`` (the
``shapenetcoco model`` commands). Only ``cli`` imports without torch.
"""
