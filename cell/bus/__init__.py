"""The bus contract: key expressions, codecs, sessions, request helpers and the messages.

Every peer speaks through this package, so it sits low: it may import only `cell.config`
(and pydantic, zenoh). Never the algorithms, the controller, the workers, the drivers,
the sim or the benchmarks.
"""
