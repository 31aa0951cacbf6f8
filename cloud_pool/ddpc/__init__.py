"""Data-driven predictive control (paper Section 2), one module per idea of the paper.

==============================================  ==============================================
paper                                           module
==============================================  ==============================================
Hankel matrices ``Up, Uf, Yp, Yf`` (eqs. 6–11)  :mod:`cloud_pool.ddpc.window` (``HankelWindow``)
predictor ``[Lw Lu]`` (eqs. 14–15)              :mod:`cloud_pool.ddpc.predictor`
control law ``u_f`` (eqs. 16–17), increment     :mod:`cloud_pool.ddpc.control`
penalty, delay-aware (committed) variant
"enough data?" before the switch (Algorithm 2)  :mod:`cloud_pool.ddpc.excitation`
one plant / ``B`` plants built from the above   :mod:`cloud_pool.ddpc.controller`,
                                                :mod:`cloud_pool.ddpc.batched`
==============================================  ==============================================

The switch from the PID to DDPC (Algorithm 2) is :mod:`cloud_pool.switching`.

Names, from the config file to the numerics: ``horizon`` is ``N``, ``columns`` is ``j``,
``lam`` is ``λ`` (``lambda`` in the TOML files: a Python keyword), ``increment_penalty`` is ``μ``.

Time alignment (strictly proper plant, ``y(k) = C x(k)``)
---------------------------------------------------------
The edge measures ``y(k)``, then applies ``u(k)``, and sends the pair as sample ``k``. So
``y(k)`` depends on ``u(.. k-1)`` only. After pushing ``(u(k), y(k))``:

* the window holds samples ``k-2N-j+2 .. k`` (``2N + j - 1`` of them);
  Hankel column ``c = 0 .. j-1`` is anchored at ``k0_c = k-N-j+2+c``: its ``Wp`` part is
  ``w_p(k0_c)`` (samples ``k0_c-N .. k0_c-1``) and its ``Uf``/``Yf`` parts are samples
  ``k0_c .. k0_c+N-1``, as in eqs. (1)–(2) and (9)–(11);
* the current past vector is ``w_p(k+1) = [y(k-N+1); ...; y(k); u(k-N+1); ...; u(k)]``, i.e. the
  anchor of the new sequence is ``k0 = k + 1``;
* the controllers' ``compute`` returns ``u_f(k+1)`` as an ``(N, m)`` array whose row ``i`` is
  ``u(k+1+i)``; the prediction it optimises is ``y_f(k+1) = [y(k+1); ...; y(k+N)]``.

Consequences: ``y(k+1)`` is fixed by ``w_p`` (``u(k)`` is in it), so the first block row of ``Lu``
is ~0, and ``u(k+N)`` reaches no predicted output, so the last block column of ``Lu`` is ~0 and
only ``lam`` (or the increment penalty) sets the last row of the result.
"""
