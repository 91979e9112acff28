"""Post-run upload of session bundles to the backend, and the ingest server that receives them.

The link speaks tus 1.0 (core, creation, creation-with-upload, checksum with sha256,
termination, expiration),
one tus upload per bundle file, then a bundle commit that the server answers with the
sha256 of every manifest file. See docs/upload.md.

Modules: :mod:`~rover.upload.tus` (protocol pieces shared by both ends),
:mod:`~rover.upload.client`, :mod:`~rover.upload.state`, :mod:`~rover.upload.local` and
:mod:`~rover.upload.throttle` (vehicle side),
:mod:`~rover.upload.tokens`, :mod:`~rover.upload.partial`, :mod:`~rover.upload.assemble`,
:mod:`~rover.upload.server`, :mod:`~rover.upload.hfrqueue`, :mod:`~rover.upload.worker`
(backend side).
"""
