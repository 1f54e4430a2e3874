"""The shared physical pieces, each a few equations with the thesis' numbers.

`power_stage` (2.43)-(2.44), `valve` (2.13)-(2.15), (2.22), (2.33)-(2.42), Table 2.4,
`flow` (2.28), (2.45), Table 2.3, `chamber` (2.23)-(2.27), (2.63)-(2.64), (3.9),
`piston` (2.29)-(2.31), (2.65), Tables 2.5-2.6, (3.5). The models in `epcjax.models` assemble
these; no equation is written twice.
"""
