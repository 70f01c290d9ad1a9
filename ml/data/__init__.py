"""Training data: the frame store reader, drive records, best labels, splits, a shard cache.

Importing this package (or any module in it) pulls in only numpy and the standard library, so
a DataLoader worker process stays light: no optical flow, no video decoder (issue 14).
"""
