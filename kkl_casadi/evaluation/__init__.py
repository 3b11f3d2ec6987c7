"""Stage 3 — evaluation: the noisy plant (Test M / Test W), the baselines, the metrics, the
figures and the report.

=============  ==============================================================================
module         what it computes
=============  ==============================================================================
``plant``      :func:`simulate_plant` under :data:`TEST_M` / :data:`TEST_W` / :data:`TEST_N`,
               initial states
``baselines``  :class:`EKF` (sampled-data), :class:`EKFContinuous`, :class:`UKF`,
               :class:`PGain`, :class:`OpenLoop`
``mhe``        :class:`MHE`, moving-horizon estimation with CasADi/IPOPT
``yardstick``  the strongest of the filters, :func:`compare_with_yardstick`
``protocol``   :class:`Protocol`, :data:`PROTOCOL_VERSION`
``metrics``    RMSE, convergence time, divergences, bootstrap intervals,
               :func:`evaluate_observers`
``figures``    the paper's figures (PNG; imports matplotlib, so it is not loaded here)
``report``     ``report.md`` of a run
``recorded``   observers on one recording at its own sample times, scores modulo 2π
=============  ==============================================================================
"""

from .baselines import EKF, UKF, EKFContinuous, OpenLoop, PGain
from .mhe import MHE
from .metrics import evaluate_observers, observer_metrics
from .protocol import DEFAULT_PROTOCOL, PROTOCOL_VERSION, Protocol
from .yardstick import compare_with_yardstick
from .plant import TEST_M, TEST_N, TEST_W, NoiseSpec, draw_initial_states, simulate_plant

__all__ = ["DEFAULT_PROTOCOL", "EKF", "EKFContinuous", "MHE", "NoiseSpec", "OpenLoop", "PGain",
           "PROTOCOL_VERSION", "Protocol", "UKF", "TEST_M", "TEST_N", "TEST_W",
           "compare_with_yardstick", "draw_initial_states", "evaluate_observers",
           "observer_metrics", "simulate_plant"]
