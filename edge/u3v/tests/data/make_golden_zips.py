#!/usr/bin/env python3
"""Writes the golden GenICam ZIPs with Python's zipfile (an encoder independent of the crate).

Run from this folder: python3 make_golden_zips.py. The Rust tests (tests/genicam_zip.rs) only read the
committed outputs; they do not need Python.
"""
import zipfile

xml = open('genicam.xml', 'rb').read()
t = (2024, 5, 17, 12, 30, 0)
with zipfile.ZipFile('genicam_deflated.zip', 'w') as z:
    z.comment = b'specfuse golden: deflated SF-VIS.xml with a directory and a text file'
    z.writestr(zipfile.ZipInfo('docs/', t), b'')
    i = zipfile.ZipInfo('docs/readme.txt', t)
    i.compress_type = zipfile.ZIP_DEFLATED
    z.writestr(i, b'The GenICam file of the emulated SF-VIS camera.\n' * 4)
    i = zipfile.ZipInfo('SF-VIS.xml', t)
    i.compress_type = zipfile.ZIP_DEFLATED
    z.writestr(i, xml)
with zipfile.ZipFile('genicam_stored.zip', 'w') as z:
    i = zipfile.ZipInfo('SF-VIS.xml', t)
    i.compress_type = zipfile.ZIP_STORED
    z.writestr(i, xml)
