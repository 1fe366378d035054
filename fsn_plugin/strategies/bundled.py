"""The bundled strategies, registered through the ``fsn_plugin`` entry-point group (as a third-party
package registers its own: docs/strategies.md)."""
from __future__ import annotations

from fsn_plugin.hookspecs import hookimpl
from fsn_plugin.strategies.baselines import IT, Finetuned, Orig
from fsn_plugin.strategies.fln import FLN, IsolatedLengths
from fsn_plugin.strategies.fsn import FSN, Composed
from fsn_plugin.strategies.lakd import LaKD
from fsn_plugin.strategies.rm import RandomMasking


@hookimpl
def fsn_register_strategies(register):
    for strategy in (Orig, IT, FSN, RandomMasking, FLN, IsolatedLengths, LaKD):
        register(strategy.name, strategy)
    register("orig+ft", Finetuned)
    register("fsn+lakd", lambda: Composed("lakd"))
    register("fsn+fln", lambda: Composed("fln"))
    register("fsn+rm", lambda: Composed("rm"))
