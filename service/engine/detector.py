"""Algorithm 1 of the paper for one stream: warmup, calibration, online chi-square testing.

Symbols (paper, Sec. IV, Algorithm 1):

===========  ==================================================================
``m``        number of channels of the stream (``y[k]`` in R^m)
``L``        context length: the forecaster sees ``B[k-L:k-1]``
``T_w``      warmup length (lines 1-3): samples stored, nothing tested
``T_c``      clean calibration window (lines 4-6): residuals ``r[k]`` collected
``alpha_s``  nominal false-alarm rate of the secondary detector
``theta``    blend of measurement and forecast written to the buffer (line 12)
``B``        context buffer, one value per time step, last ``L`` kept
``y_hat``    one-step forecast of ``y_tilde[k]`` from ``B[k-L:k-1]`` (lines 5, 9)
``g_s``      ``(y_tilde - y_hat)' sigma_hat^-1 (y_tilde - y_hat)`` (line 10)
``tau_s``    threshold from :mod:`fmguard.engine.thresholds` (line 7)
===========  ==================================================================

The buffer on an alarm: Algorithm 1 writes nothing to ``B`` on an alarm (line 12 updates it
only when there is no alarm), which leaves a hole, since a forecaster needs one value per time
step; the authors' script writes ``theta*y_hat + (1-theta)*y_tilde``, which still lets a fraction
``1-theta`` of the corrupted sample into the context. Here the forecast ``y_hat`` itself is
written on an alarm: the buffer keeps one value per step, and no part of a sample judged
corrupted ever enters it, so a sustained attack cannot drag the forecast towards itself. The
cost is that after a true change of the plant, or once an undetected attack has been absorbed
into ``B`` and then stops, the forecasts stay on the old trajectory and the stream keeps
alarming (measured with ``ar`` on the paper's single-sensor mitigation run: the alarms never
stop after the attack ends). A false alarm can start the same lock-in where the forecaster's
forecasts of its own forecasts drift (seen with ``ar`` on slow oscillations whose period is
longer than ``L``: 3 of 10 synthetic 34-channel streams). Two ways out, both explicit:
:meth:`StreamDetector.recalibrate` (or reconfigure) by the operator, or ``readmit_after=N`` in
the config, which writes the measurement again (line 12's blend) once ``N`` alarms in a row
have passed. ``readmit_after`` is off by default because it hands the buffer back to an
attacker who keeps attacking for ``N`` steps; the run of consecutive alarms is reported
either way (``consecutive_alarms``).

Calibration samples are written to ``B`` as received (line 5, "update B"): the calibration
window is assumed clean, as in the paper.

Two profiles
------------
``profile="paper"`` is Algorithm 1 as written (kept for ``fmguard reproduce``): ``sigma_hat``
of line 7, the ``exact`` (or Prop. 1) threshold, the one per-step test, the protected buffer.

``profile="default"`` is what holds on feeds the detector was not built on (measured by
``fmguard evaluate``). Measured on what the paper profile does there (field notes 6): the
first false alarm locks the stream in (99.96 % alarms on independent IEEE-14 trajectories),
and the Gaussian threshold fires at 10-86x its rate. The default profile changes these things:

1. *Calibration that holds* (:mod:`.covariance`, :mod:`.thresholds`): ``T_c = max(500, 20 m)``;
   ``sigma_hat`` shrunk (Ledoit-Wolf); the threshold from the calibration scores themselves,
   cross-fitted over 5 contiguous folds (each fold scored with the covariance of the others,
   so the scores are out-of-sample): conformal where the window has enough scores for
   ``alpha``, a peaks-over-threshold tail fit where not, and never below the ``exact`` F
   value; ``sigma_hat`` then follows the plant slowly on non-alarmed residuals.
2. *More tests, one budget* (:mod:`.sequential`, :mod:`.subspace`, :mod:`.replay`): beside
   the per-step ``g_s`` (``step``), an upper CUSUM on the normal scores of ``g_s``
   (``cusum``: sustained small shifts, ramps), a lower one (``lower``: frozen sensors,
   replayed constants, vanished noise; with ``cusum_ceiling`` (30 by default), each is held
   at most that many steps of its drift above its threshold, so that an alarm ends with its
   evidence: :mod:`.sequential`, it never adds an alarm), a replay fingerprint (``replay``)
   and the horizon test (``horizon``, :mod:`.horizon`: each measurement against the forecast
   made ``h`` steps before it, for smooth corruption a one-step forecaster follows); opt-in,
   the measurement against the channel subspace of calibration (``subspace`` per step,
   ``subspace_mean`` windowed, ``subspace_cusum``: a bias on a few coupled channels, for as
   long as it lasts; not in the default set, see :data:`BUDGET` for what they cost on plants
   whose calibration window does not span their operating range), and the cross-channel
   ``parity`` test (:mod:`.parity`, opt-in: constraints between channels learned online over
   minutes, for grids and other plants with algebraic coupling; frozen for ``parity_settle``
   steps from the onset of a forecast test's alarm run, while a plant's transient settles).
   ``alpha_s`` is the budget
   of the default tests together: each gets a share (:data:`BUDGET`), so by the union bound
   the stream's nominal alarm rate is at most ``alpha_s`` under the tests' assumptions
   (exchangeable, independent calibration-like scores). Each alarm names the tests that
   fired.
3. *No lock-in* (quarantine and re-synchronisation): the protected buffer ``B`` keeps
   forecasts in place of alarmed samples, and a raw buffer keeps the measurements. While
   alarms last, the forecaster also runs on the raw buffer; once ``resync_after``
   consecutive samples are explained by their own recent past (``g`` from the raw forecast
   within ``tau_s``, and no test that does not depend on the buffer firing: ``lower``,
   ``subspace``, ``replay``, ``constant``), ``B`` is re-synchronised from the raw buffer
   and a ``resync`` event is raised. Leakage, stated: an attacker whose corrupted trajectory
   is self-consistent (forecastable from its own past) and invisible to the cross-channel,
   lower-tail and replay tests is re-admitted after ``resync_after`` alarmed steps, with a
   ``resync`` event the operator sees. A bias on coupled channels stays visible through the
   subspace tests, a replay through the fingerprint, a freeze through the lower CUSUM.
3b. *Level changes* (``resync_level``, default profile): a plant's abrupt event (a load or a
   large consumer switching, a setpoint change) is a jump the one-step tests report at its
   onset, as they must (nothing tells it from a bias's onset). Two things made it cost about
   ten alarms: a forecaster refitted on a window that ends in a jump rings for several steps
   (``ar``: its one-step residual at 0.1-110x the threshold for 6-8 steps, measured on the
   water network and the thermal plant), so the raw forecast took that long to explain
   ``resync_after`` samples in a row; and after the resync the window still held the jump,
   so the ringing raised a second run. So a sample also explains itself when the previous
   measurement does (``g`` of ``y[k] - y[k-1]`` within ``tau_s``: a level held), and when
   the ``resync_after`` samples of a resync all held a level, the history before the alarm
   run is moved, in both buffers, by ``d``, the mean residual of those samples against
   ``B``'s forecasts, on the channels where ``d`` stands out of the noise (:data:`LEVEL_Z`
   sd of a ``resync_after``-sample mean; event ``level_shift`` beside the ``resync``,
   counted in :attr:`StreamDetector.level_shifts`), and the resync sample enters ``B`` as
   measured (line 12's blend would mix in the ringing forecast): the forecaster sees the
   plant at its new level, not a jump. A trajectory the raw forecast explains but the
   previous sample does not (a ramp or an oscillation moving more than the noise per step) is
   re-synchronised as before, its history unmoved (moving it too cost the mass-spring ramp's
   detection).
   Measured (forecaster ``ar``, alpha_s = 0.001): an event costs 3 alarms (the onset and the
   samples to the resync); over an attack-free hour the water network 1.59x -> 0.75x alpha_s
   (longest run 12 -> 4), the reactor 1.77x -> 1.63x, the thermal plant 0.90x -> 0.78x (run
   10 -> 3), the grids and the tank unchanged (0.71-0.80x); on plant variants with events
   5-15x as often, 3.0-4.1x -> 1.6-2.2x (``experiments/plant_variants.py``); ``fmguard
   reproduce all`` 177 of 180 trials before and after.
   Leakage, stated: a corrupted trajectory that holds a level (or is forecastable from its
   own past) and trips no buffer-independent test is re-admitted after ``resync_after``
   alarmed steps as before, and the context then shows it as the plant's new level from
   the start of the window; the onset-only detections this cost are listed in the README
   ("Evaluating").
3c. *Abrupt onsets* (``resync_jump``, default profile, since 2026-12-24): where the run's
   first sample was abrupt (its one-step residual above ``resync_jump`` times the step
   threshold, 1 by default: the ``step`` test fired on it) and the next sample holds the new
   level (3b.) and is self-consistent, the resync and the level move happen at that next
   sample instead of ``resync_after`` samples on: a plant's switch costs its onset's one
   alarm. A corruption that is not abrupt (a ramp, the smooth Theorem 1 and 2 attacks, noise
   removal) or does not hold a level keeps the ``resync_after`` samples of quarantine.
   Measured (forecaster ``ar``, alpha_s = 0.001, the same runs with ``resync_jump = 0``): the
   water network switching every 30 s 2.17x -> 1.27x over 10 minutes, every 60 s 1.77x ->
   1.19x, the busy thermal plant 1.46x -> 1.32x, ``cstr`` with a noisy feed 1.35x -> 1.21x
   (plant variants, seed 3); over 3 minutes ``water`` 1.07x -> 0.95x, ``cstr`` at alpha_s =
   0.005 1.98x -> 1.44x; the cost: the thermal plant 1.07x -> 1.24x over 3 minutes (a
   setpoint change's transient after an early resync raised a CUSUM run), a replay caught
   (two alarms) 3 steps in instead of 1 on the grids (its onset no longer holds two more
   alarms before the fingerprint fires); ``fmguard reproduce all`` (seeds 0-2) and every
   other detection of ``fmguard evaluate`` unchanged. Measured and not adopted: resyncing
   after one held sample whatever the onset (water every 30 s 1.2x too, but the paper grid's
   Theorem 2 attack lost in one of two 3-minute trials and noise removal on the grids
   flagged on 45 % / 28 % of its steps instead of 74 % / 63 %: smooth corruptions hold a
   level too). Leakage, stated: a corruption with an abrupt onset that holds a level and
   trips no buffer-independent test is re-admitted after 1 alarmed step instead of
   ``resync_after``. The history is moved at that resync only where the onset sample also
   moved from the sample before it by more than the step test allows
   (:meth:`StreamDetector._stepped`, since 2026-12-24): a forecaster's surprise on a
   fast-moving feed is no level change, and moving the window for one had fed itself (100
   moves in 150 s on ``experiments/feed_pathologies.py``'s ``jitter`` feed).
   A resync overrules the buffer-dependent tests' alarms in their online corrections too
   (:meth:`fmguard.engine.adaptive.AdaptiveThreshold.overrule`): they count the tests'
   alarms, not the superset of exceedances against the protected buffer.
4. *Degenerate channels*: a channel the forecaster predicts exactly over calibration
   (constant, or noiseless) is set aside (``degenerate``, reported) instead of restarting
   calibration forever on a singular ``sigma_hat``; if it then moves, the ``constant`` test
   fires once and calibration restarts with it included (event ``recalibrate``).
5. *Feeds whose noise level moves* (:mod:`.scale`): the upper-tail tests (``step``,
   ``cusum``) compare ``g_s`` with ``tau_s`` times a local scale ``s >= 1`` (an exponentially
   weighted mean of the clipped, normalised ``g_s`` over past steps, half-life
   ``scale_halflife``), so a loud regime is one short burst of alarms instead of one long
   run; ``s >= 1`` keeps the calibrated guarantee (the test is only more conservative). The
   lower side keeps the calibrated reference (against the louder of the calibrated and the
   tracked ``sigma_hat``), and where the calibration window repeated samples exactly
   (counted or coarsely quantised values) a run of exact repeats up to twice the longest one
   of calibration is no evidence for ``lower`` (the stated cost: a freeze of such a feed is
   flagged only once it outlasts that); ``repeat_allowance`` raises that allowance for a feed
   the operator knows to stall (a metrics exporter, report by exception), at the same stated
   cost: a freeze shorter than the allowance is not flagged by ``lower``. A stream also
   learns it (``repeat_learn``, default 3, since 2026-12-25): once 3 holds longer than the
   allowance have each ended with the feed moving again (each flagged by ``lower`` for as
   long as it outlasted the allowance), runs up to twice the longest of them, at most
   :data:`REPEAT_LEARN_CAP` ``T_c``, are no evidence for ``lower`` (event
   ``repeats_learned``, ``learned_repeats`` in status). Holds that come and go are part of
   such a feed: a steady tank behind a quantiser five noise sd coarse held its vector for
   40-70 samples where its calibration window held 5 and ran at 10.36x and 5.70x alpha_s
   over 10 minutes (seeds 21 and 5; 0.86x and 0.90x with it), and univariate series whose
   value holds exactly for 50-600 samples at a time ran at 35-60 % alarms (15-40 % with
   it). Leakage, stated: an attacker who freezes the feed 3 times, each time flagged for the
   whole freeze and each an alarm run the operator sees, then freezes it for up to twice as
   long is not flagged by ``lower`` (a longer freeze is, once it outlasts the allowance; a
   freeze of the feed to its end, the evaluation's, is caught that much later); and no
   automatic recalibration (9.) comes within ``T_c`` of a hold longer than calibration's, so
   a stream never calibrates on its learned holds. Where the sample
   vector repeated exactly on more than half of calibration's samples
   (:data:`HELD_FRACTION`), the CUSUMs' reference is the scores of the samples that moved
   (a reference mostly of ties at zero ranks every moving sample at its top, and the upper
   CUSUM then alarmed every few dozen samples of a noisy stretch: 3.0-3.5 % of the online
   steps of two series of ``experiments/univariate.py``, 0.03-0.09 % after), and with fewer
   than :data:`MIN_MOVING` of those both CUSUMs are off, with the reason. A hold the
   allowance covers (calibration's, the operator's or a learned one) is no evidence for the
   replay fingerprint either (since 2026-12-25): a hold matches itself at every lag, so a
   continuous feed whose link dropped for 1-3 s now and then, the whole vector held, was
   flagged by ``replay`` for each outage whatever the allowance, and with the held samples
   kept out of ``B`` by step and CUSUM alarms too (6.73x and 23.35x alpha_s over 15 minutes
   with ``repeat_allowance`` above the outages' length, 1.08x and 1.39x with this;
   ``experiments/feed_pathologies.py --kinds held-out``, ``outage``). Calibration's
   near-match rate leaves the holds out for the same reason (one outage inside the window
   had turned the fingerprint off for the stream's life), except where the window held its
   vector on more than :data:`HELD_FRACTION` of its samples: its few moves measure
   nothing. Leakage, stated: the same as for ``lower``, a freeze up to the allowance is not
   flagged by ``replay``; a longer one is, once it outlasts it (the fingerprint's runs kept
   counting meanwhile, so at once).
6. *Thresholds that hold for hours* (:mod:`.adaptive`): ``step`` compares ``g_s`` with
   ``tau_s s c`` and each CUSUM its sum with its threshold times its own factor, every factor
   in ``[adapt_min, adapt_max]`` (0.5, raised to its chi-square guard, and 8; the CUSUMs'
   floor is 1, :data:`FLOORED`)
   corrected online from that test's own isolated alarms (adaptive conformal inference,
   ``adapt_rate``), so each long-run rate is held at its share of ``alpha_s`` on any
   sequence, from above and, where the factor stays off its floor, from below (the bounds
   are in the module), while a sustained attack, a run longer than
   ``adapt_run``, never raises them. The horizon test has its own local scale and factor.
7. *Held channels* (:func:`held_channels`: a channel that repeats its previous value exactly
   on more than :data:`HELD_FRACTION` of calibration's samples: a sample-and-hold analyser,
   a sticky valve's position, a report-by-exception point). Line 12 writes them as measured
   (``theta = 1`` on them): calibration writes its samples as received (line 5), and the
   blend turned each update of a held channel into a transient calibration never saw (the
   forecast of a blended step rings for 6-10 steps, which the upper CUSUM then reported:
   18 of the 39 alarms of a 3-minute ``cstr`` trial). Where another channel stays in it,
   they also leave the per-step statistic, as they leave the horizon test: between updates
   their residual is exactly zero, and a window holds a handful of their updates (five of a
   2 s analyser in ``T_c = 500`` samples at 50 Hz), so each update scored 10-100 sd of a
   variance estimated from those few, and a valve that moved on one calibration sample had
   nearly none in the other folds (its cross-fitted score, and so ``tau_s``, reached 2.8e15:
   the step test off on every channel). Their changes are not tested (the stated cost: a
   window this short cannot calibrate a test of them); their forecasts stand in for them on
   an alarm like any channel's, and status lists them (``held_channels``). A channel that
   never moved in calibration is still set aside as constant (``constant``).
8. *One budget for the stream* (``handover``, default profile): the shares of 2. split
   ``alpha_s`` by the union bound, so the stream runs at ``alpha_s`` only where every test
   uses its share, and most plants' ``lower``, ``replay`` and CUSUMs do not (measured: 0.31-
   0.65x ``alpha_s`` at 0.005). So the step correction (6.) targets, at each online step,
   ``alpha_t = alpha_step + max(0, R - u_hat)``, ``R`` the shares of :data:`HANDED_OVER`
   and ``u_hat`` the rate of the steps so far on which another test alarmed and ``step``
   did not (with a prior of :data:`HANDOVER_PRIOR` alarms at rate ``R``): the
   budget the others leave, ``step`` takes. The guarantee, stated: the correction holds
   ``step``'s counted rate at the mean of ``alpha_t`` within its bound (:mod:`.adaptive`:
   adaptive conformal inference with a moving target keeps the same bound), so the
   stream's rate, ``step``'s plus the others'-only ``u``, is at most ``alpha_s`` plus that
   bound and the prior's transient wherever the others stay within their shares (each is
   held there by its own correction); a sequence on which the others alarm (an attack they
   flag, a feed that freezes) raises ``u_hat`` and hands the budget back: ``step`` returns
   to its share, never below it. It only ever lowers the step threshold, within the floor
   of 6., which it needs lower than before (``adapt_min`` 0.5, raised to its chi-square
   guard; at 0.9 the floor held ``step`` under its target on calibration-like data, whose
   conformal threshold from 500 scores is conservative). Measured (forecaster ``ar``): on
   white noise (3 channels, 3 streams x 40,000 steps, ``alpha_s = 0.01``) the stream ran at
   0.57-0.64 % with the shares alone, 0.45-0.71 % with the handover and the floor at 0.9,
   0.95-0.98 % with both (``tests/unit/test_handover.py``); over 3 minutes (2 trials) at
   ``alpha_s = 0.005`` the paper grid 0.52 -> 0.83x, the realistic grids 0.53 -> 0.67x and
   0.57 -> 0.69x, the tank 0.62 -> 0.79x, the water network 0.70 -> 0.90x, ``cstr`` 0.87 ->
   0.98x; at 0.001 ``cstr`` 1.28 -> 1.40x and the paper grid 0.36 -> 0.54x, the rest
   unchanged (3 minutes hold about one prior's worth of steps); over an hour (seed 0) the
   physical plants 0.71-0.85x -> 0.89-0.98x at 0.001 and 0.62-0.65x -> 0.92-0.98x at 0.005,
   the water network 0.76 -> 0.86x and 0.69 -> 0.93x, ``cstr`` 0.85 -> 1.01x and 0.78 ->
   0.97x, the longest runs the same; no detection lost (``fmguard evaluate``, ``fmguard
   reproduce``, the demo's ten seeds). Not moved: a threshold calibrated on a loud start
   (the tank's hour at seed 7, 0.09 -> 0.12x) sits at its floor, whatever the budget.
9. *A calibration window louder than what followed* (``recalibrate_low``): a window that
   held a plant event (a setpoint change, a start-up transient, a switch) puts ``tau_s`` far
   into a tail the feed does not have: 9,038 for 6 channels (the chi-square quantile is
   about 24) on the thermal plant with finer sensors at seed 3501, whose step test then
   raised no alarm in 10 minutes. The correction (6.) pulls the threshold down to its floor
   and no further (the floor keeps a quiet stretch from leaving a threshold ordinary noise
   trips in bursts), so such a stream ran below its rate for good: 0.36x over the tank's
   hour at seed 7500, the step and horizon corrections at their floors. Once the step
   correction sits at its floor with implausibly few alarms for its rate (the binomial lower
   tail below :data:`RECAL_P` = 1e-6, :func:`fmguard.engine.adaptive.held_low`: evidence
   that the window's tail is not the feed's; status warns from 1e-3), checked every 100
   online steps, and no test has alarmed for ``T_c`` steps, the stream calibrates again
   from the next sample (event ``recalibrate``, counted in :attr:`low_recalibrations`), at
   most ``recalibrate_low`` = 2 times in its life; after that, or with 0, status only
   warns. Measured (forecaster ``ar``, ``experiments/recalibrate-low-2026-12-24.md``): the
   tank's loud-start hour at seed 7500 0.36 -> 0.78x alpha_s = 0.001 (one recalibration,
   at minute 7.6); of 48 attack-free hours at seeds 101 and 202 the two at or below the
   band's edge, both thermal, 0.50 -> 0.73x and 0.33 -> 0.91x, the other 46 exactly as
   before; the finer thermal plant at seed 3501 recalibrated at minute 6, after which it
   ran near its share. Leakage, stated: for ``T_c`` samples after each recalibration no test
   runs (the stream is calibrating, as at its start), and an attack that makes the feed
   quieter than its window without any test alarming for ``T_c`` steps is calibrated on:
   at most twice, each an event the operator sees; an attack another test flags (a freeze,
   a noise removal: ``lower`` alarms throughout) holds it off. The opt-in ``parity`` test
   is carried over such a recalibration when the active channels stay the same (since
   2026-12-25; before, it started learning again and was off for about 9 minutes at
   50 Hz): its constraints are between the measurements, which a residual
   covariance refitted on a quieter window does not change, and its learning sums and
   validation scores are its own.
10. *A spike in the calibration window* (``calibration_guard``, since 2026-12-25): the paper
   assumes the window clean (line 5 writes every sample to ``B``), and a real window holds
   bad data. One 30-sd spike in a univariate window (an AR(1) series, forecaster ``ar``)
   stood in the context for ``L`` steps and the forecasts of the next 8 samples missed by
   6-30 sd (the fit's echo of it), ``sigma_hat`` came out 6.7 where the residuals' variance
   was about 1, ``tau_s`` 208 where the chi-square quantile is 9, and the stream raised no
   alarm in 3,449 online samples (three seeds: 0.00 % against 0.5 %). Online an alarm keeps
   such a sample out of ``B``; in calibration nothing did, so the window's residuals were
   not those the online phase sees. Now, after :data:`CAL_GUARD_MIN` = 64 residuals, a
   calibration residual is a spike where its statistic ``sum((r - median)^2 / sd^2)`` puts
   the vector at :data:`CAL_GUARD_RADIUS` = 2 times the radius a Gaussian vector of its
   ``m`` channels passes with probability :data:`CAL_GUARD_P` = 1e-6 (one channel alone:
   9.8 sd for one channel, 18.8 for 34, a sample the online step test alarms on, heavy
   tail or not; a frame of zeros a historian wrote for a dropout, 10 sd on each of six
   channels, as a vector), the sd from the window's 95th percentile of ``|r - median|``
   (:func:`guard_bounds`), and at :data:`CAL_GUARD_PEAK` = 2 times the radius of the
   largest ordinary residual the window has shown (a coarse quantiser's flicker between
   two levels is no spike). Its forecast stands in ``B`` on the channels beyond the 1e-6
   radius of one (4.9 sd; every channel where none is), the raw ring keeping the
   measurement, as an alarm's does online. Up to ``resync_after`` = 3 spikes in a row are
   a burst of bad data, protected, and so is a longer run, up to ``L`` samples, whose
   samples repeat one value exactly on their spiked channels (a frame: a dropout the
   historian filled with zeros or a sentinel, sample after sample); one spike more makes
   the run a step's onset, not bad data: its samples go back into ``B`` as measured,
   their residuals after the first become those against the raw buffer's forecasts
   (which the batch forecasts beside ``B``'s while a run lasts, as in quarantine: the
   window holds what it would have held without the guard; voided where a caller gives
   no raw forecast), and the guard waits for a sample that is no spike; a frame the
   window ends inside is a step where it is longer than ``resync_after``. Frames since
   2026-12-25: a dropout of 4 to 15 zeros (80-300 ms at 50 Hz) had gone into the window as
   a step's onset and held the step test at 0.02-0.04 % against its share of 0.25 %
   (0.33-0.37 % now, two seeds). Every run up to ``L`` as a burst was tried and not
   adopted: a feed whose own bursts move (clipped CPU load,
   ``experiments/univariate.py``, ``cpu``) had them set aside and alarmed on each online,
   1.6-2.6 % at 4 of 18 seeds (0.1-0.5 % before, alpha_s 0.5 %). A protected sample
   whose cross-fitted score exceeds :data:`CAL_GUARD_GROSS` = 10 times the step
   threshold of the window's other scores, one that alone would set the threshold, is
   left out of ``sigma_hat``, the cross-fitted
   covariances and the scores the thresholds and references come from (counted:
   ``calibration_spikes``); with its score kept the 30-sd spike still put ``tau_s`` at 84.
   A frame of zeros for one sample or two in a six-channel window had the covariance take
   its common move and the step test run at 0.04-0.06 % against its share of 0.25 %
   (0.35-0.39 % with the guard, three seeds).
   The guarantee then reads: each test's rate on samples like the window's bulk, and a
   sample that far out is bad data the step test reports (a feed with such samples more
   often than ``alpha_s`` runs above its rate by theirs). The window's first 64 residuals
   come before the guard has a bound, and a spike among them (or at the warmup's end)
   raises the residuals after it; they are judged at the fit, against the residuals more
   than ``L`` after them (:meth:`StreamDetector._guard_look_back`, where ``T_c >= 128 +
   L``): each spike there that is not a step's onset is marked and the ``L`` residuals made
   with it in the context are voided (the same AR(1) series with its spike at sample 45,
   49, 50, 51 or 60 instead, three seeds each: without the guard ``tau_s`` 55-454 and
   0.00-0.03 % alarms; with it 9.2-12.5 and 0.20-0.43 % at 14 of the 15, and 25 and 0.20 %
   where the spike was the warmup's last sample). That one is no residual, and the
   forecast of the next sample can get it right by chance: its echo two samples on was the
   spike, and the echo before it (8 sd) set ``tau_s`` at 25 (no step alarm in 2,449
   online samples). A spike among the first ``L`` whose measurement moved less than half
   its residual, with no measurement of the window before it beyond the one-channel
   bound, is the forecast's echo of the warmup's end, and the residuals before it are
   voided too (:meth:`StreamDetector._echo_of_warmup`, since 2026-12-25: 18 of 18
   seed-positions at samples 49-51, six seeds, ``tau_s`` within 4 % of the clean
   window's; without the second condition the catch-up after a level shift in the window
   was taken for one, and a ``shifts`` series moved 0.26 -> 0.17 %). A look-back spike
   whose next sample holds its value is a step's onset unless it opens a frame
   (:meth:`StreamDetector._frame_end`: the value repeated exactly, then left by a jump
   within ``L``): a frame is bad data, voided with the ``L`` after its end (since
   2026-12-25: two or five zeros among the first 64 residuals of the six-channel window
   had been a step's onset, ``tau_s`` 7-9 times the clean window's and no step alarm
   online). Bounds tried first,
   each measured and changed (``experiments/calibration-guard-2026-12-25.md``): 10 robust
   sd (1.4826 MAD) on every ``m`` protected 1-3 samples a window of the realistic grids'
   Student-t sensors,
   and their 3-minute rates rose (0.91 -> 0.97x, 1.15 -> 1.21x, the water network 1.07 ->
   1.18x); the MAD scaled to ``m`` made every fifth sample of a historian's interpolation a
   spike (0.65 -> 0.07x); without the peak rule a coarse quantiser's flicker was (the
   coarse tank at seed 21 0.86 -> 1.17x, at seed 3 0.37 -> 0.32x); one channel at a time
   missed the frame of zeros. Not covered: a burst of more than ``resync_after`` bad samples
   that move (taken as a step's onset), and a channel whose 95th percentile is 0 (it holds
   its value: left alone). Cost, calibration only
   (``benchmarks/calibration_guard_cost.py``, 34 channels, two runs beside other work):
   8.3-13.1 us a calibration step against 3.1-3.2 us without it, the fit 5.7-10.4 ms
   against 4.9-6.2 ms (the bounds refreshed every 64 residuals instead of as the window
   doubles: 26-28 us).
"""

from __future__ import annotations

import base64
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any, Literal, cast, overload

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy import stats

from ..forecasters.base import SeriesKey
from .adaptive import AdaptiveThreshold, factor, floor_for, guard_for, held_low
from .buffer import Ring, push_blend, push_pair
from .covariance import CovarianceTracker, ledoit_wolf, residual_statistic, sample_covariance
from .horizon import FarForecasts, HorizonTest
from .online_tests import CUSUM, HORIZON, LOWER, REPLAY, STEP, online_step, pack_params
from .parity import Parity
from .replay import ReplayFingerprint
from .scale import LocalScale
from .sequential import Cusum, NormalScores, long_run_factor
from .subspace import Subspace, WindowMean
from .thresholds import ThresholdKind, empirical_threshold, threshold

#: kept under its first name for callers of the paper's estimator
sigma_hat_from_residuals = sample_covariance

Profile = Literal["default", "paper"]
TestName = Literal[
    "step",
    "cusum",
    "lower",
    "subspace",
    "subspace_mean",
    "subspace_cusum",
    "replay",
    "parity",
    "horizon",
]
#: the tests of the default profile; ``constant`` (a degenerate channel moved) is always on
TESTS: tuple[str, ...] = ("step", "cusum", "lower", "replay", "horizon")
#: share of ``alpha_s`` each test gets; the default set adds up to 1 (union bound: 0.5 +
#: 0.2 + 0.15 + 0.05 + 0.1; before the horizon test, :mod:`.horizon`, joined it, ``step``
#: had 0.6). The
#: subspace tests are opt-in (``tests=(..., "subspace")``) and each adds its share on top:
#: they see a bias on a few coupled channels for as long as it lasts, but measured by
#: ``fmguard evaluate`` they also alarm, for as long as it lasts, on a legitimate move of the
#: plant into a direction its calibration window never visited (a thermal setpoint change:
#: one trial of two in alarm for 2,587 steps; on the realistic IEEE-14 grid ``subspace_mean``
#: and ``subspace_cusum`` followed slow load-driven motion: 91 % and 21 % nominal alarms).
#: They suit plants whose calibration spans their operating range. ``parity`` (:mod:`.parity`,
#: opt-in, its share on top as well) learns the constraints between channels online over
#: minutes instead: on the realistic grids it holds its share and flags a bias or a ramp on
#: 99.7-100 % of its steps; on plants without algebraic coupling (thermal, tank) it alarms
#: on the first excitation the learning window did not see.
BUDGET: dict[str, float] = {
    "step": 0.5,
    "cusum": 0.2,
    "lower": 0.15,
    "replay": 0.05,
    "subspace": 0.15,
    "subspace_mean": 0.1,
    "subspace_cusum": 0.1,
    "parity": 0.15,
    "horizon": 0.1,
}
#: samples averaged by the windowed subspace test (0.5 s at 50 Hz)
SUBSPACE_WINDOW = 25
FOLDS = 5
#: reference of the lower CUSUM: a frozen sensor drives z to its minimum (about -3.3 for
#: T_c = 680), so a large reference loses little delay and makes the lower side robust to
#: the small downward shift of online scores against the cross-fitted ones (about -0.1)
LOWER_KAPPA = 1.0
#: the CUSUMs' ceiling, in steps of each side's drift above its threshold (:mod:`.sequential`;
#: 0: none). A CUSUM alarm then ends about that many steps after its evidence instead of as
#: long after it as the evidence lasted; the cost is coverage of a persistent attack with weak
#: evidence, whose ``S`` dips below the threshold from the ceiling. Measured (``fmguard
#: evaluate``, forecaster ``ar``, 3 minutes, 2 trials): noise removal on the thermal plant
#: flagged on 98 % of its steps without, 85 / 91 / 95-96 / 96 % with 3 / 6 / 10 / 30; on the
#: tank 88-89 % against 82 / 84 / 86 / 87.5 %. The default since 2026-12-24 is 30: on
#: univariate series a 507-sample freeze left the lower CUSUM alarming through the next 549
#: noisy samples (``experiments/univariate.py --seeds 6``: a run of 1,113 without, 519 with
#: 30: the freeze itself, flagged), and every nominal rate over 3 minutes was the same.
CUSUM_CEILING = 30.0
#: half-life (steps) of the subspace test's level tracking on non-alarmed samples
SUBSPACE_HALFLIFE = 250.0
_SUBSPACE_LAM = 1.0 - 2.0 ** (-1.0 / SUBSPACE_HALFLIFE)
#: the local scale's shortest default half-life (:mod:`.scale`); the default is
#: ``max(100, T_c / 5)`` steps: 100 at ``T_c = 500``, 136 at the IEEE-14 grid's 680. Shorter
#: follows a heteroscedastic feed more closely and hands a slow attacker more (measured with
#: the paper's short windows, T_c = 20: a 4-step half-life halved the stealthy detections)
SCALE_HALFLIFE_MIN = 100.0
#: the horizon test's own local scale (:mod:`.horizon`) has this many times the step test's
#: half-life: consecutive ``h``-step scores share ``h - 1`` steps, so an average over the
#: same number of steps holds about ``h`` times fewer independent ones, and a smooth attack
#: near the horizon threshold raised the shorter one within its own length (the paper grid's
#: Theorem 2 attack, 51 steps: ``s_h`` 1.04 -> 1.41 in the two trials of 30 it was missed)
HORIZON_HALFLIFE_FACTOR = 2.0
#: the online correction rate ``eta`` of the step and both CUSUM thresholds
#: (:mod:`.adaptive`): 5 % per counted alarm; the rate bound over N steps is
#: ``alpha + (log c_max + eta run) / (eta N)``
ADAPT_RATE = 0.05
#: the corrections' warm start (:mod:`.adaptive`): once a test's alarm episodes are
#: implausible under its rate, its rate jumps to ``ADAPT_BOOST`` times ``eta`` and decays
#: back as ``T_0 / (T_0 + n - t0)``, ``T_0 = ADAPT_WARMUP T_c`` online steps
ADAPT_BOOST = 4.0
ADAPT_WARMUP = 5
#: the corrections' cap ``c_max`` (:mod:`.adaptive`): 8 since 2026-12-24 (4 before: one
#: hour of the reactor with sticky valves, ``cstr`` at seed 7501, needed 5.4-7.9 and ran at
#: 2.16x alpha_s with its step correction at 4 from minute 24 on; 1.09x with 8)
ADAPT_MAX = 8.0
#: the corrections' floor ``c_min`` (:mod:`.adaptive`, two-sided): a threshold calibrated on a
#: window louder than what follows is pulled down to this fraction of itself, no further, and
#: never below the guard of :func:`fmguard.engine.adaptive.guard_for` (where a chi-square
#: statistic, or one with the calibration scores' law, would run at ten times its rate; at
#: most 0.72 of the threshold for 3 channels at 5e-4, 0.87 for 34), which is what binds at
#: 0.5. 0.9 before the budget handover (module doc,
#: 8.): that floor held ``step`` below its share on calibration-like data (its conformal
#: threshold from 500 scores is conservative), and the handover could not move it
ADAPT_MIN = 0.5
#: automatic recalibrations in a stream's life where the step correction sits at its floor with
#: implausibly few alarms for its rate (``recalibrate_low``, module doc, 9.)
RECALIBRATE_LOW = 2
#: ended holds (runs of exact repeats of the sample vector longer than the allowance) after
#: which a stream takes holds as part of its feed (``repeat_learn``, module doc, 5.)
REPEAT_LEARN = 3
#: the learned allowance is at most this many calibration windows (a longer hold is always
#: evidence for ``lower``)
REPEAT_LEARN_CAP = 4
#: a calibration residual is a spike where its statistic, in sd from the window's median
#: (sd estimated as the 95th percentile of ``|r - median|`` over :data:`Q95_GAUSS`), puts
#: the vector at :data:`CAL_GUARD_RADIUS` times the radius a Gaussian vector of its ``m``
#: channels passes with probability :data:`CAL_GUARD_P` (``calibration_guard``, module doc,
#: 10.): one channel alone 9.8 sd for one channel, 11.1 for 3, 18.8 for 34
CAL_GUARD_P = 1e-6
CAL_GUARD_RADIUS = 2.0
#: the 95th percentile of ``|z|`` for a standard Gaussian ``z``
Q95_GAUSS = 1.959963984540054
#: a spike must also be this many times the radius of the window's largest ordinary
#: residual (a coarse quantiser's flicker between two levels is no spike: module doc, 10.)
CAL_GUARD_PEAK = 2.0
#: the window's residuals before the guard applies (a power of two: its bounds are refreshed
#: as the window doubles)
CAL_GUARD_MIN = 64
#: a protected sample whose score exceeds this many times the threshold of the window's
#: other scores is left out of ``sigma_hat`` and the thresholds (module doc, 10.)
CAL_GUARD_GROSS = 10.0
#: the evidence a recalibration of 9. waits for: the step correction's counted alarms at its
#: floor this improbable under its rate (the binomial lower tail; status warns at 1e-3).
#: Measured at 1e-3 (forecaster ``ar``): the coarsely quantised tank at seed 3500, quiet for
#: its first eight minutes, recalibrated twice and ran its hour at 0.66x instead of 0.86x
#: (the window was not louder than the feed: its first minutes were quieter than the rest);
#: at 1e-6 it does not recalibrate, and the loud windows of 9. still do
RECAL_P = 1e-6
#: the budget handover's prior (``handover``, module doc, 8.): the other tests are taken to
#: have used their shares for this many alarms' worth of steps before any is counted
HANDOVER_PRIOR = 3.0
#: the tests whose unused shares the step test takes over (``handover``): the default
#: profile's others, which split ``alpha_s`` with it (the opt-in ``subspace`` and ``parity``
#: tests have shares on top of ``alpha_s`` and keep them; their alarms count in ``u_hat``)
HANDED_OVER = ("cusum", "lower", "replay", "horizon")
#: the tests whose correction has that floor: the one-shot ones. A CUSUM's alarms come in
#: runs (its sum stays above its threshold for several steps), a lowered CUSUM threshold
#: lengthens them, and runs longer than ``adapt_run`` are not counted to raise it again
#: (measured with 0.9 on both CUSUMs too: a ``lower`` run of 8 on a thermal plant variant
#: where the floor at 1 had 3); the CUSUMs keep the calibrated threshold as their floor
FLOORED = frozenset({"step", "horizon"})
#: an alarm run whose first sample's ``g_s`` was above this many times the step threshold (an
#: abrupt onset: 1, the ``step`` test fired on it), its level held by the next sample,
#: re-synchronises at that next sample (module doc, 3c.)
RESYNC_JUMP = 1.0
#: a resync moves the history of a channel whose level changed by more than this many sd of
#: the mean of ``resync_after`` residuals (module doc, 3b.)
LEVEL_Z = 3.0
#: a channel that repeats its previous value exactly on more than this fraction of
#: calibration's samples holds its value (sample-and-hold, report by exception, counts):
#: the horizon test leaves it out (:mod:`.horizon`)
HELD_FRACTION = 0.5
#: the horizon test clips each channel's one-step residual at this many calibrated sd
#: (:mod:`.horizon`): a single bad sample is the step test's, not a trajectory's drift
HORIZON_CLIP = 3.0
#: the horizon test bounds each channel's forecast revision at this many robust sd of
#: calibration's revisions (:func:`revision_bound`, :mod:`.horizon`)
HORIZON_REVISION_CLIP = 20.0
#: fewest calibration scores for the ``empirical`` threshold (below: the ``exact`` F value)
MIN_EMPIRICAL = 40
#: fewest calibration samples to learn the channel subspace
MIN_STRUCTURE = 100
#: fewest calibration samples that moved (not an exact repeat of the previous sample vector)
#: for the CUSUMs' reference scores, where calibration held its value (module doc, 5.)
MIN_MOVING = 100
#: fewest calibration samples to measure the replay near-match rate (every pair within H)
MIN_REPLAY = 20


class DetectorError(ValueError):
    """A sample or a configuration the detector cannot use."""


class StepFailed(DetectorError):
    """A step that raised where it must not (a defect of the engine, e.g. a singular matrix
    it should have prevented): :func:`fmguard.engine.step_batch` returns it in the pair's
    place (the exception as ``__cause__``) so that the batch's other streams are stepped; the
    service answers the sample with ``step_failed`` and logs the exception."""


class Phase(StrEnum):
    WARMUP = "warmup"
    CALIBRATION = "calibration"
    ONLINE = "online"


class DetectorParams(BaseModel):
    """A stream's detector parameters (Algorithm 1 plus the default profile's), without ``m``.

    ``None`` means "the profile's default", resolved by :class:`DetectorConfig` once ``m`` is
    known: ``T_w = L + 1``; ``T_c`` = ``max(20, 3 m)`` (paper) or ``max(500, 20 m)`` (default);
    ``threshold`` = ``exact`` (paper) or ``empirical`` (default); ``tests`` = ``("step",)``
    (paper) or all of :data:`TESTS` (default); ``resync_after`` = off (paper) or 3 (default);
    ``track_halflife`` = off (paper) or ``10 T_c`` steps (default); ``scale_halflife`` = off
    (paper) or ``max(100, T_c / 5)`` steps (default, :mod:`.scale`); ``adapt_rate`` = off
    (paper) or :data:`ADAPT_RATE` (default, :mod:`.adaptive`); ``adapt_warmup`` = off (paper)
    or :data:`ADAPT_WARMUP` ``T_c`` steps (default, the corrections' warm start). The
    service's stream configuration embeds these fields (``fmguard.runtime.StreamSpec``).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    profile: Profile = Field(default="default", description="'default', or 'paper' (Algorithm 1)")
    L: int = Field(default=50, ge=2, le=16384, description="context length")
    T_w: int | None = Field(default=None, ge=2, description="warmup samples (default L+1)")
    T_c: int | None = Field(default=None, ge=2, description="calibration residuals")
    alpha_s: float = Field(default=0.005, gt=0.0, lt=1.0, description="nominal FAR budget")
    theta: float = Field(
        default=0.8,
        ge=0.0,
        le=1.0,
        description="buffer blend (line 12; the default profile writes held channels as measured)",
    )
    threshold: ThresholdKind | None = Field(
        default=None, description="'empirical' (default profile), 'exact' (F) or 'chi2'"
    )
    readmit_after: int | None = Field(
        default=None,
        ge=1,
        description="write measurements to B again after this many alarms in a row (off: None)",
    )
    resync_after: int | None = Field(
        default=None,
        ge=0,
        description="re-synchronise B after this many self-consistent alarmed samples (0: off)",
    )
    resync_level: bool = Field(
        default=True,
        description="a level change re-synchronises in resync_after samples: the previous "
        "measurement also explains a sample, and B's history before the alarm run moves to "
        "the new level (False: the raw forecast alone, the raw buffer as it is)",
    )
    resync_jump: float = Field(
        default=RESYNC_JUMP,
        ge=0.0,
        description="with resync_level, an alarm run whose first sample was abrupt (its "
        "one-step g_s above this many times the step threshold) and whose next sample holds "
        "the new level re-synchronises at that next sample (0: off, resync_after always)",
    )
    track_halflife: float | None = Field(
        default=None, ge=0.0, description="half-life of sigma_hat tracking in steps (0: off)"
    )
    scale_halflife: float | None = Field(
        default=None, ge=0.0, description="half-life of the local scale in steps (0: off)"
    )
    adapt_rate: float | None = Field(
        default=None, ge=0.0, le=1.0,
        description="online correction rate eta of the step and CUSUM thresholds (0: off)",
    )  # fmt: skip
    adapt_max: float = Field(
        default=ADAPT_MAX, ge=1.0, le=100.0, description="largest correction of any threshold"
    )
    adapt_min: float = Field(
        default=ADAPT_MIN, gt=0.0, le=1.0,
        description="smallest correction of the step and horizon thresholds: a test quieter "
        "than its rate pulls its threshold down to this fraction of the calibrated one, never "
        "below where a Gaussian statistic of its channels would run at ten times its rate (1: "
        "the calibrated threshold is a floor; the CUSUMs' floor is always 1)",
    )  # fmt: skip
    adapt_run: int = Field(
        default=5, ge=1, le=1000, description="longest alarm run the correction counts"
    )
    adapt_boost: float = Field(
        default=ADAPT_BOOST, ge=1.0, le=100.0,
        description="the online corrections' warm start: once a test's alarm episodes are "
        "implausible under its rate, its correction's rate jumps to this many times adapt_rate "
        "and decays back over (adapt_boost - 1) adapt_warmup steps",
    )  # fmt: skip
    adapt_warmup: int | None = Field(
        default=None, ge=0,
        description="T_0 of the corrections' warm start, in online steps (default 5 T_c; 0: "
        "no warm start)",
    )  # fmt: skip
    recalibrate_low: int = Field(
        default=RECALIBRATE_LOW, ge=0, le=1000,
        description="calibrate again, at most this many times in a stream's life, when the "
        "step correction sits at its floor with implausibly few alarms for its rate (the "
        "calibration window was louder than what followed; event recalibrate; 0: report it "
        "only)",
    )  # fmt: skip
    tests: tuple[TestName, ...] | None = Field(default=None, description="tests to run")
    cusum_kappa: float = Field(default=0.5, gt=0.0, le=3.0, description="CUSUM reference")
    cusum_ceiling: float = Field(
        default=CUSUM_CEILING, ge=0.0, le=1000.0,
        description="each CUSUM is held at most this many steps of its drift above its "
        "threshold: an alarm run ends about that many steps after its evidence (0: no ceiling)",
    )  # fmt: skip
    repeat_allowance: int = Field(
        default=0,
        ge=0,
        description="runs of exact repeats of the sample vector up to this many samples are "
        "no evidence for `lower` or `replay` (a feed known to stall or hold its value; 0: "
        "twice the longest run of the calibration window alone)",
    )
    calibration_guard: bool = Field(
        default=True,
        description="a calibration residual far out (2x the 1e-6 Gaussian radius of the "
        "vector in robust sd; at most resync_after in a row: bad data, not a step) puts the "
        "forecast in the buffer, as an alarm does online; one whose score is 10x the "
        "others' threshold is left out of sigma_hat and the thresholds (calibration_spikes "
        "in status)",
    )
    repeat_learn: int = Field(
        default=REPEAT_LEARN, ge=0, le=1000,
        description="after this many holds (runs of exact repeats longer than the allowance, "
        "each flagged by `lower`) that ended with the feed moving again, runs up to twice the "
        "longest of them (at most 4 T_c) are no evidence for `lower` or `replay` (event "
        "repeats_learned; 0: never)",
    )  # fmt: skip
    handover: bool = Field(
        default=True,
        description="the step test runs at its share plus what the stream's other tests "
        "(cusum, lower, replay, horizon) have left of theirs so far, so the stream's rate, "
        "not each test's, is held at alpha_s (default profile with adapt_rate; false: each "
        "test at its share)",
    )
    replay_history: int = Field(default=250, ge=2, le=5000, description="replay lags H")
    replay_window: int = Field(default=4, ge=2, le=1000, description="replay run W")
    parity_learn: int = Field(
        default=15000, ge=100, le=1_000_000,
        description="non-alarmed samples the parity test learns its constraints from",
    )  # fmt: skip
    parity_window: int = Field(
        default=50, ge=2, le=10000, description="samples per block in parity learning"
    )
    parity_ratio: float = Field(
        default=1.5, gt=1.0, le=10.0,
        description="largest block-to-noise variance ratio of a parity constraint",
    )  # fmt: skip
    parity_halflife: float = Field(
        default=3000.0, ge=0.0, description="half-life of the parity mean's tracking (0: off)"
    )
    parity_max_run: int = Field(
        default=0, ge=0, le=10_000_000,
        description="a parity alarm run this long sends the test back to learning (0: never)",
    )  # fmt: skip
    parity_settle: int = Field(
        default=100, ge=0, le=1_000_000,
        description="steps the parity test is frozen from the onset of a forecast test's "
        "alarm run, for the plant's transient to settle (under 10 % of its steps in the long "
        "run, 3 settles' worth at once; 0: never)",
    )  # fmt: skip
    horizon: int = Field(
        default=16, ge=2, le=128,
        description="h of the horizon test: samples between a forecast and the one it tests",
    )  # fmt: skip
    horizon_halflife: float | None = Field(
        default=None, ge=0.0,
        description="half-life of the horizon test's own local scale in steps (None: twice "
        "scale_halflife; 0: off)",
    )  # fmt: skip


class DetectorConfig(DetectorParams):
    """:class:`DetectorParams` for a stream of ``m`` channels, every default resolved."""

    m: int = Field(ge=1, le=4096, description="channels per sample")

    @model_validator(mode="before")
    @classmethod
    def _resolve(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        d = dict(data)
        paper = d.get("profile", "default") == "paper"
        m = int(d.get("m", 1))
        L = int(d.get("L", 50))
        defaults = {
            "T_w": L + 1,
            "T_c": max(20, 3 * m) if paper else max(500, 20 * m),
            "threshold": "exact" if paper else "empirical",
            "tests": ("step",) if paper else TESTS,
            "resync_after": 0 if paper else 3,
        }
        for key, value in defaults.items():
            if d.get(key) is None:
                d[key] = value
        if d.get("track_halflife") is None:
            d["track_halflife"] = 0.0 if paper else 10.0 * int(d["T_c"])
        if d.get("scale_halflife") is None:
            T_c = int(d["T_c"])
            d["scale_halflife"] = 0.0 if paper else max(SCALE_HALFLIFE_MIN, 0.2 * T_c)
        if d.get("horizon_halflife") is None:
            d["horizon_halflife"] = HORIZON_HALFLIFE_FACTOR * float(d["scale_halflife"])
        if d.get("adapt_rate") is None:
            d["adapt_rate"] = 0.0 if paper else ADAPT_RATE
        if d.get("adapt_warmup") is None:
            d["adapt_warmup"] = 0 if paper else ADAPT_WARMUP * int(d["T_c"])
        return d

    @model_validator(mode="after")
    def _check(self) -> DetectorConfig:
        if self.calibration_length <= self.m:
            raise ValueError(
                f"T_c={self.T_c} must exceed m={self.m}: a covariance estimated from T_c "
                f"residuals is singular otherwise"
            )
        if self.profile == "paper" and set(self.tests or ()) - {"step"}:
            raise ValueError("profile 'paper' runs Algorithm 1's one test: tests=('step',)")
        return self

    # the resolved values, typed: ``_resolve`` fills every ``None`` default of DetectorParams
    @property
    def calibration_length(self) -> int:
        """``T_c``."""
        assert self.T_c is not None
        return self.T_c

    @property
    def threshold_kind(self) -> ThresholdKind:
        """``threshold``."""
        assert self.threshold is not None
        return self.threshold

    @property
    def test_names(self) -> tuple[TestName, ...]:
        """``tests``."""
        assert self.tests is not None
        return self.tests

    @property
    def resync_steps(self) -> int:
        """``resync_after`` (0: off)."""
        assert self.resync_after is not None
        return self.resync_after

    @property
    def tracking_halflife(self) -> float:
        """``track_halflife`` (0: off)."""
        assert self.track_halflife is not None
        return self.track_halflife

    @property
    def tau_s(self) -> float:
        """The parametric threshold (Prop. 1 or the exact F form); for ``empirical`` its floor."""
        return threshold(self.threshold_kind, self.m, self.alpha("step"), self.calibration_length)

    def alpha(self, test: str) -> float:
        """The share of ``alpha_s`` test ``test`` runs at (all of it in the paper profile)."""
        if self.profile == "paper":
            return self.alpha_s
        return self.alpha_s * BUDGET[test]


@dataclass(slots=True)
class Step:
    """What one call of Algorithm 1's loop produced for sample ``k`` (1-based, as the paper).

    ``tests`` names the tests that fired (empty when there is no alarm); ``events`` what the
    detector did beside testing (``resync``, ``level_shift``, ``recalibrate``).

    A value: nothing changes a step once made (:func:`dataclasses.replace` makes a new one).
    Not ``frozen``: one is built per sample, and a frozen dataclass of these 12 fields cost
    4.7 us to construct here against 0.7 us (``object.__setattr__`` per field); the same holds
    for the runtime's per-sample records (:class:`fmguard.runtime.events.StepRecord`, ...).
    """

    k: int
    phase: Phase
    y_tilde: np.ndarray | None
    y_hat: np.ndarray | None
    residual: np.ndarray | None
    g_s: float | None
    tau_s: float | None
    alarm: bool
    estimate: np.ndarray | None
    missing: bool = False
    tests: tuple[str, ...] = ()
    events: tuple[str, ...] = ()

    @property
    def test(self) -> str | None:
        """The tests that fired, joined by ``+`` (``None`` without an alarm)."""
        return "+".join(self.tests) if self.tests else None

    def to_dict(self) -> dict[str, Any]:
        def vec(a: np.ndarray | None) -> list[float] | None:
            return None if a is None else [float(v) for v in a]

        return {
            "k": self.k,
            "phase": self.phase.value,
            "y_tilde": vec(self.y_tilde),
            "y_hat": vec(self.y_hat),
            "residual": vec(self.residual),
            "g_s": self.g_s,
            "tau_s": self.tau_s,
            "alarm": self.alarm,
            "estimate": vec(self.estimate),
            "missing": self.missing,
            "tests": list(self.tests),
            "events": list(self.events),
        }


class _Online:
    """What calibration learned (default profile): active channels, tests and their state."""

    def __init__(self) -> None:
        self.active: np.ndarray = np.zeros(0, dtype=bool)  # channels in sigma_hat
        self.all_active = False  # active.all(), kept: the per-step path skips the indexing
        self.degenerate_tol: np.ndarray = np.zeros(0)  # |r_i| allowed on set-aside channels
        self.scores: NormalScores | None = None
        self.cusum: Cusum | None = None
        self.tracker: CovarianceTracker | None = None
        self.subspace: Subspace | None = None
        self.subspace_tau: float | None = None
        self.subspace_scores: NormalScores | None = None
        self.subspace_cusum: Cusum | None = None
        self.subspace_mean: WindowMean | None = None
        self.replay: ReplayFingerprint | None = None
        self.parity: Parity | None = None  # on the active channels
        self.scale: LocalScale | None = None
        self.adaptive: AdaptiveThreshold | None = None  # on step's threshold
        self.adaptive_cusum: AdaptiveThreshold | None = None  # on the upper CUSUM's
        self.adaptive_lower: AdaptiveThreshold | None = None  # on the lower CUSUM's
        self.horizon: HorizonTest | None = None  # the h-step test (.horizon)
        #: the longest run of exact repeats of the sample vector in calibration (quantised or
        #: counted values); online, a run of repeats up to twice as long is no evidence of
        #: a freeze for the lower test
        self.repeats = 0
        self.repeat_run = 0  # the current run of exact repeats
        #: holds seen online that outlasted the allowance and ended, the longest of them, and
        #: the allowance learned from them (``repeat_learn``, module doc, 5.)
        self.hold_episodes = 0
        self.hold_longest = 0
        self.learned_repeats = 0
        #: the newest sample of a hold longer than calibration's allowance (learned or not:
        #: no automatic recalibration within ``T_c`` of one, module doc, 9.)
        self.last_hold_k = 0
        #: line 12's blend per channel: ``theta``, and 1 on a channel that holds its value
        #: (:func:`held_channels`; module doc, 7.)
        self.theta: np.ndarray = np.zeros(0)
        #: the channels that hold their value and that the per-step statistic leaves out
        #: (module doc, 7.): not active, not set aside as constant either
        self.held: np.ndarray = np.zeros(0, dtype=bool)
        self.off: dict[str, str] = {}  # test -> why it is off
        self.sigma_cal: np.ndarray | None = None
        self.mismatch = 1.0  # tr(sigma_cal^-1 sigma_now) / m, checked every 100 steps
        self.steps = 0
        #: whether the step's tests run compiled (:func:`_compiled_tests_apply`; None: not
        #: decided yet, on the first online step)
        self.compiled: bool | None = None
        self.params: np.ndarray | None = None  # online_step's parameters, when compiled
        self.kargs: tuple | None = None  # its arguments that change only with the arrays
        self.u = np.zeros(0)  # its scratch u = sigma^-1 r (m values once online)
        #: the budget handover (module doc, 8.): the online steps alarmed by another test
        #: and not by ``step`` (``steps`` counts them all)
        self.handover_u = 0.0


class StreamDetector:
    """Algorithm 1 for one stream, split into a pure :meth:`context` and an :meth:`update`.

    The split lets one forecaster call serve many streams (:func:`fmguard.engine.step_batch`).

    Examples
    --------
    A noiseless sinusoid is forecast exactly by the embedded AR forecaster, so a bias after
    calibration is an alarm (Algorithm 1 as written: ``profile="paper"``):

    >>> import numpy as np
    >>> from fmguard.forecasters.ar import ARForecaster
    >>> cfg = DetectorConfig(m=1, L=30, T_w=31, T_c=20, alpha_s=0.005, profile="paper")
    >>> det = StreamDetector(cfg)
    >>> ar = ARForecaster(order=2)
    >>> noise = np.random.default_rng(0).normal(0, 0.01, 80)
    >>> y = [np.array([np.cos(0.3 * k) + noise[k]]) for k in range(80)]
    >>> phases = [det.step(y_k, ar).phase.value for y_k in y[:51]]
    >>> phases[30], phases[31], phases[50]
    ('warmup', 'calibration', 'calibration')
    >>> det.step(y[51] + 1.0, ar).alarm
    True
    """

    def __init__(self, config: DetectorConfig) -> None:
        self.config = config
        self.k = 0
        #: this detector's series to a stateful forecaster (step_batch's block keys; a copy
        #: gets its own)
        self.series_key = SeriesKey()
        self._B = Ring(config.m, config.L)  # the protected buffer of Algorithm 1
        self._B_raw = Ring(config.m, config.L)  # the measurements (quarantine, resync)
        self._r: list[np.ndarray] = []  # calibration residuals r[k]
        self._y: list[np.ndarray] = []  # calibration measurements (subspace, replay)
        #: the horizon test's forecasts waiting for their samples, and calibration's
        #: h-step residuals with their position in the window (module .horizon)
        self._far: FarForecasts | None = None
        if "horizon" in config.test_names and config.profile != "paper":
            self._far = FarForecasts(config.horizon, config.m)
        self._r_h: list[np.ndarray] = []
        self._r_h_at: list[int] = []
        #: the calibration guard (module doc, 10.): its bounds (:class:`GuardBounds`), the
        #: positions in the window of the samples it protected and of the residuals it voided
        #: (made with a spike in the context, or a step's without a raw forecast), and its
        #: run (n > 0: the newest n samples were protected; -1: a step was re-admitted,
        #: until a sample that is no spike)
        self._cal_robust: GuardBounds | None = None
        self._cal_spikes: list[int] = []
        self._cal_void: list[int] = []
        self._cal_run = 0
        #: the residuals against the raw buffer's forecasts of the run's samples after its
        #: first (position, residual; None where the caller gave no raw forecast): the
        #: window's, should the run turn out a step (not in snapshots: voided after one)
        self._cal_raw: list[tuple[int, np.ndarray | None]] = []
        #: samples the guard left out of the last calibration's ``sigma_hat``
        self.calibration_spikes = 0
        self.sigma_hat: np.ndarray | None = None
        self.sigma_hat_inv: np.ndarray | None = None
        self.tau_s: float | None = None
        self.calibration_error: str | None = None
        self.consecutive_alarms = 0
        self._consistent = 0  # self-consistent samples in a row while quarantined
        #: of those, the ones in a row the previous measurement explained (a level held), and
        #: the sum of their residuals against B's forecasts: the level they hold (3b.)
        self._held = 0
        self._level = np.zeros(config.m)
        self._on: _Online | None = None
        #: the parity test and its active channels over a low-rate recalibration (9.)
        self._parity_carry: tuple[np.ndarray, Parity] | None = None
        self._theta_all = np.full(config.m, config.theta)  # line 12's theta, every channel
        #: the budget handover (module doc, 8.): the step test's own share and the shares it
        #: may take over (0: off)
        self._handover_base = config.alpha("step")
        self._handover_R = (
            _handed_over(config)
            if config.handover and config.profile != "paper" and config.adapt_rate
            else 0.0
        )
        #: the prior's steps ``N_0``: :data:`HANDOVER_PRIOR` alarms at rate ``R``
        self._handover_N0 = HANDOVER_PRIOR / self._handover_R if self._handover_R else 0.0
        self.resyncs = 0
        #: resyncs that moved the history to a new level (event ``level_shift``, 3b.)
        self.level_shifts = 0
        #: automatic recalibrations after a calibration window louder than what followed
        #: (``recalibrate_low``, module doc, 9.)
        self.low_recalibrations = 0
        #: the step of the newest alarm of any test (0: none yet)
        self.last_alarm_k = 0
        self.alarms_by_test: dict[str, int] = {}
        self._stagger = 0
        #: set by the caller (the runtime's calibration budget, :attr:`calibration_due`): the
        #: window is complete but its fit waits; the samples that arrive meanwhile are line 5
        #: samples (buffered, not tested) and the fit, when it runs, uses the first ``T_c``
        self.hold_calibration = False
        #: a forecast of the next step made ahead of its sample (:func:`.batch.prefetch`):
        #: ``(forecaster, point, far)``, ``point`` from the buffer(s) as they are now, ``far``
        #: the horizon test's value of the same forecast (None without it); any change of
        #: the buffers drops it
        self.ahead: tuple[object, np.ndarray, np.ndarray | None] | None = None

    # ------------------------------------------------------------------ phases
    @property
    def phase(self) -> Phase:
        """Phase of the *next* sample: warmup, calibration, or online."""
        T_w = self.config.T_w  # per step: the field, not a property
        assert T_w is not None  # resolved by DetectorConfig
        if self.k < T_w:
            return Phase.WARMUP
        if self.sigma_hat is None:
            return Phase.CALIBRATION
        return Phase.ONLINE

    @property
    def needs_forecast(self) -> bool:
        return self.phase is not Phase.WARMUP

    @property
    def horizon(self) -> int:
        """Forecast values this detector uses per step: ``h`` with the horizon test, else 1."""
        return 1 if self._far is None else self._far.h

    def note_far(self, forecast: np.ndarray) -> None:
        """Keep the ``h``-th value of the forecast made for the next sample (the forecast of
        sample ``k + h``), for the horizon test (:mod:`.horizon`); call before the step."""
        if self._far is not None and np.isfinite(forecast).all():
            self._far.put(self.k + self._far.h, forecast)

    @property
    def needs_raw_forecast(self) -> bool:
        """Quarantined (an alarm run with resynchronisation on), or the calibration guard
        protected the previous sample (module doc, 10.): forecast the raw buffer too."""
        return (bool(self.config.resync_after) and self.consecutive_alarms > 0) or (
            self._cal_run > 0
        )

    @property
    def m(self) -> int:
        return self.config.m

    @property
    def paper(self) -> bool:
        return self.config.profile == "paper"

    # ------------------------------------------------------------------ buffer
    def context(self) -> np.ndarray:
        """``B[k-L:k-1]`` as an ``[m, n]`` array (``n <= L``), oldest first."""
        return self.context_view().copy()

    def context_view(self) -> np.ndarray:
        """:meth:`context` without the copy (read-only use within one step: batching)."""
        return self._B.view()

    def raw_context_view(self) -> np.ndarray:
        """The last ``L`` measurements (forecasts only where samples were missing)."""
        return self._B_raw.view()

    @property
    def last_buffered(self) -> np.ndarray | None:
        """The newest buffer value ``B[k]`` (None while empty)."""
        if not self._B.n:
            return None
        return self._B.newest().copy()

    def _push(self, value: np.ndarray, raw: np.ndarray | None = None) -> None:
        """``value`` onto ``B`` and ``raw`` (default ``value``) onto the raw ring."""
        self.ahead = None
        push_pair(self._B, self._B_raw, value, value if raw is None else raw)

    def _push_blend(self, y_tilde: np.ndarray, y_hat: np.ndarray) -> None:
        """Line 12: ``B <- theta y~[k] + (1 - theta) y_hat[k]``; the raw ring gets ``y~[k]``."""
        self.ahead = None
        push_blend(self._B, self._B_raw, y_tilde, y_hat, self._theta())

    def _theta(self) -> np.ndarray:
        """Line 12's ``theta`` per channel: calibration's (held channels at 1) once online in
        the default profile, else ``theta`` on every channel."""
        on = self._on
        if on is not None and on.theta.size:
            return on.theta
        return self._theta_all

    def validate(self, y_tilde: np.ndarray) -> np.ndarray:
        """``y_tilde`` as a float64 vector of this stream's shape; :class:`DetectorError` if it
        has the wrong shape or a NaN or inf. :meth:`advance` takes what this returns."""
        return self._check("y_tilde", y_tilde)

    @overload
    def _check(self, name: str, v: np.ndarray) -> np.ndarray: ...
    @overload
    def _check(self, name: str, v: np.ndarray | None) -> np.ndarray | None: ...
    def _check(self, name: str, v: np.ndarray | None) -> np.ndarray | None:
        if v is None:
            return None
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (self.m,):
            raise DetectorError(f"{name} must have shape ({self.m},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise DetectorError(f"{name} contains NaN or inf")
        return a

    # ------------------------------------------------------------------ Algorithm 1
    def update(self, y_tilde: np.ndarray, y_hat: np.ndarray | None = None, y_hat_raw=None) -> Step:
        """Consume sample ``k = self.k + 1`` given its forecast ``y_hat`` from :meth:`context`
        (and ``y_hat_raw`` from :meth:`raw_context_view` when :attr:`needs_raw_forecast`)."""
        return self.advance(
            self.validate(y_tilde), self._check("y_hat", y_hat), self._check("y_hat", y_hat_raw)
        )

    def advance(
        self, y_tilde: np.ndarray, y_hat: np.ndarray | None, y_hat_raw: np.ndarray | None = None
    ) -> Step:
        """:meth:`update` on arrays already validated (by :meth:`validate`, and finite
        forecasts of shape ``(m,)``): the batched path validates each sample once."""
        on = self._on
        if on is not None and on.kargs is not None and y_hat_raw is None and y_hat is not None:
            # online on the compiled path since an earlier step (the common case)
            self.k += 1
            if self._repeat_step(on, y_tilde):  # holds learned: the Python tests from now on
                return self._online(y_tilde, y_hat, None, learned=True)
            return self._online_compiled(y_tilde, y_hat)
        phase = self.phase
        if phase is not Phase.WARMUP and y_hat is None:
            raise DetectorError(f"a forecast is needed in the {phase.value} phase")
        self.k += 1
        cfg = self.config

        if phase is Phase.WARMUP:
            # lines 1-3: store y~[k] in B
            self._push(y_tilde)
            return Step(self.k, phase, y_tilde, None, None, None, None, False, y_tilde)

        y_hat = cast(np.ndarray, y_hat)  # past warmup: not None (checked above)
        if phase is Phase.CALIBRATION:
            # line 5: collect r[k] = y~[k] - y_hat[k]; update B (calibration window assumed clean)
            r = y_tilde - y_hat
            self._r.append(r)
            self._y.append(y_tilde)
            if self._far is not None:
                far = self._far.get(self.k)
                if far is not None:
                    self._r_h.append(y_hat - far)  # the revision (module .horizon)
                    self._r_h_at.append(len(self._r) - 1)
            spiked = self._calibration_spike(r, y_tilde, y_hat_raw)
            if spiked is None:
                self._push(y_tilde)
            else:  # a spike: its forecast stands in B for it (module doc, 10.)
                self._push(np.where(spiked, y_hat, y_tilde), y_tilde)
            events: tuple[str, ...] = ()
            if len(self._r) >= cfg.calibration_length and not self.hold_calibration:
                self._finish_calibration()
            return Step(self.k, phase, y_tilde, y_hat, r, None, None, False, y_tilde, False, (),
                        events)  # fmt: skip

        if self.paper:
            return self._online_paper(y_tilde, y_hat, y_tilde - y_hat)  # line 9
        return self._online(y_tilde, y_hat, y_hat_raw)

    def _online_paper(self, y_tilde: np.ndarray, y_hat: np.ndarray, r: np.ndarray) -> Step:
        cfg = self.config
        # line 10: g_s[k] = r' sigma_hat^-1 r
        g_s = float(r @ self.sigma_hat_inv @ r)
        alarm = g_s > cast(float, self.tau_s)  # line 11 (tau_s is set once online)
        self.consecutive_alarms = self.consecutive_alarms + 1 if alarm else 0
        readmit = cfg.readmit_after is not None and self.consecutive_alarms > cfg.readmit_after
        if alarm and not readmit:
            # protected buffer: the forecast stands in for the corrupted sample (module doc)
            self._push(y_hat, y_tilde)
            estimate = y_hat
        elif alarm:
            # readmission after readmit_after alarms in a row (module doc); still an alarm
            self._push_blend(y_tilde, y_hat)
            estimate = y_hat
        else:
            # line 12: B <- theta y~[k] + (1 - theta) y_hat[k]
            self._push_blend(y_tilde, y_hat)
            estimate = y_tilde
        tests = ("step",) if alarm else ()
        if alarm:
            self.alarms_by_test["step"] = self.alarms_by_test.get("step", 0) + 1
        return Step(self.k, Phase.ONLINE, y_tilde, y_hat, r, g_s, self.tau_s, alarm, estimate,
                    False, tests)  # fmt: skip

    def _statistic(
        self, y_tilde: np.ndarray, y_hat: np.ndarray
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """Lines 9-10 on the shrunk, tracked ``sigma_hat``: ``(g_s, u, r)`` with
        ``r = y~ - y_hat``, ``u = sigma_hat^-1 r_a`` and ``g_s = r_a' u`` on the active
        channels ``a`` (one compiled pass when every channel is active)."""
        on = self._on
        assert on is not None  # online: calibration happened
        inv = on.tracker.inv if on.tracker is not None else self.sigma_hat_inv
        assert inv is not None
        if on.all_active:
            r, u = np.empty(self.config.m), np.empty(self.config.m)
            return residual_statistic(y_tilde, y_hat, inv, r, u), u, r
        r = y_tilde - y_hat
        ra = r[on.active]
        u = inv @ ra
        return float(ra @ u), u, r

    def _tests(
        self, y_tilde: np.ndarray, y_hat: np.ndarray, tau_s: float, fired: list[str]
    ) -> tuple[float, np.ndarray, np.ndarray, float]:
        """The step, CUSUM and lower tests of an online step (appended to ``fired``);
        returns ``(g_s, u, r, c_s)``, ``c_s`` the step threshold's factor."""
        cfg, on = self.config, self._on
        assert on is not None  # online: calibration happened
        # the per-step test (line 10-11) on the shrunk, tracked sigma_hat, against the
        # threshold times the local scale (upper-tail tests only, module .scale)
        g_s, u, r = self._statistic(y_tilde, y_hat)
        s = 1.0 if on.scale is None else on.scale.s
        c_s = s * factor(on.adaptive)  # module .adaptive
        step_alarm = g_s > tau_s * c_s
        if on.adaptive is not None:
            on.adaptive.update(step_alarm)
        if step_alarm and "step" in cfg.test_names:
            fired.append("step")
        if on.cusum is not None:
            assert on.scores is not None  # set with the CUSUM
            z_up = on.scores(g_s / s)
            # the lower side against the louder of the calibrated and the tracked sigma_hat
            # (tracking follows a loud regime; coming back to calibration's noise is no freeze)
            c = max(1.0, on.mismatch)
            z = z_up if s == c == 1.0 else on.scores(g_s * c)
            if self._hold_allowed(on):
                z = 0.0  # a repeat no longer than calibration's: neutral for `lower`
            up, low = on.cusum.update(z_up, z, factor(on.adaptive_cusum), factor(on.adaptive_lower))
            if on.adaptive_cusum is not None:
                on.adaptive_cusum.update(up)
            if on.adaptive_lower is not None:
                on.adaptive_lower.update(low)
            if up:
                fired.append("cusum")
            if low:
                fired.append("lower")
        return g_s, u, r, c_s

    def _online_compiled(self, y_tilde: np.ndarray, y_hat: np.ndarray) -> Step:
        """:meth:`_online` of a stream that is not quarantined, where
        :func:`_compiled_tests_apply` holds: the tests, the local scale, the replay
        fingerprint, line 12 and the tracker in one compiled pass
        (:func:`fmguard.engine.online_tests.online_step`), the bookkeeping here. Kept
        short: at S = 100 streams it runs 5,000 times a second."""
        on = self._on
        assert on is not None
        if self._handover_R:
            self._handover(on)
        tr, rp, B = on.tracker, on.replay, self._B
        kargs = on.kargs
        if (
            kargs is None
            or (tr is not None and kargs[0] is not tr.inv)  # the tracker's refresh
            or (rp is not None and kargs[13] is not rp._lead_ring)  # new replay leads
        ):
            kargs = on.kargs = self._kernel_args()
        on.steps += 1
        track = tr is not None and not tr.refresh_due()  # else: the refresh, below
        r = np.empty(self.config.m)
        far = None if on.horizon is None else cast(FarForecasts, self._far).get(self.k)
        args: tuple[Any, ...] = (*kargs, far is not None, _NO_VECTOR if far is None else far)
        flags, g_s, c_s = online_step(
            y_tilde, y_hat, r, on.u, on.mismatch, 0 if rp is None else rp._n,
            0 if rp is None else rp._head, B.head, track, *args,
        )  # fmt: skip
        if rp is not None:  # ReplayFingerprint.update's bookkeeping
            rp._head = (rp._head + 1) % rp.H
            rp._n = min(rp._n + 1, rp.H)
            if rp._head == rp.lead_at:
                rp._choose_leads()
        fired = _FIRED[flags & _TESTS_MASK]
        tau_s = cast(float, self.tau_s)
        if fired:
            if not flags & STEP:
                on.handover_u += 1.0
            self.consecutive_alarms += 1
            self.last_alarm_k = self.k
            for t in fired:
                self.alarms_by_test[t] = self.alarms_by_test.get(t, 0) + 1
            self._push(y_hat, y_tilde)  # protected buffer: the forecast stands in
            return Step(self.k, Phase.ONLINE, y_tilde, y_hat, r, g_s, tau_s * c_s, True,
                        y_hat, False, fired, ())  # fmt: skip
        # the kernel wrote line 12 into both rings and stepped the tracker
        self.consecutive_alarms = 0
        self._consistent = self._held = 0
        self.ahead = None
        B._advance()
        self._B_raw._advance()
        periodic = (on.steps + self._stagger) % 100 == 0
        if tr is not None:
            if track:
                tr.updates += 1
            else:
                tr.update(r, g_s, on.u)  # the refresh step (its inverse from sigma)
            if periodic:
                self._check_mismatch()
        step = Step(self.k, Phase.ONLINE, y_tilde, y_hat, r, g_s, tau_s * c_s, False,
                    y_tilde, False, (), ())  # fmt: skip
        if periodic and self._low_due():
            return self._recalibrated_low(step)
        return step

    def _kernel_args(self) -> tuple:
        """The arguments of :func:`fmguard.engine.online_tests.online_step` that change
        only with the detector's arrays (the tracker's refresh replaces its inverse, the
        replay fingerprint its lead channels every ``H`` steps: :meth:`_online_compiled`
        checks both)."""
        on = self._on
        assert on is not None and on.params is not None and self.tau_s is not None
        a, b, lo = on.adaptive, on.adaptive_cusum, on.adaptive_lower
        cu, sc, ns = on.cusum, on.scale, on.scores
        assert a is not None and b is not None and lo is not None
        assert cu is not None and sc is not None and ns is not None
        tr, rp = on.tracker, on.replay
        if tr is not None:
            if not (tr.sigma.flags.c_contiguous and tr.inv.flags.c_contiguous):
                tr.sigma = np.ascontiguousarray(tr.sigma)  # e.g. restored from a snapshot
                tr.inv = np.ascontiguousarray(tr.inv)
            inv: np.ndarray | None = tr.inv
            sigma, lam = tr.sigma, tr.lam
        else:
            inv, sigma, lam = self.sigma_hat_inv, _NO_MATRIX, 0.0
        assert inv is not None
        if rp is not None:
            replay = (True, rp._ring, rp._leads, rp._lead_ring, rp._run, rp._z, rp._inv_d,
                      rp._thresh)  # fmt: skip
        else:
            replay = (False, _NO_MATRIX, _NO_INDEX, _NO_MATRIX, _NO_INDEX, _NO_VECTOR,
                      _NO_VECTOR, 0.0)  # fmt: skip
        B, R = self._B, self._B_raw
        assert B.head == R.head and B.L == R.L  # pushed in step since they were made
        hz = on.horizon
        if hz is not None:
            horizon = (hz.idx, hz.clip, hz.inv, hz._r, hz.pack(), cast(AdaptiveThreshold,
                       hz.adaptive).values, cast(LocalScale, hz.scale).values, hz.values,
                       hz.gv)  # fmt: skip
        else:
            horizon = (_NO_INDEX, _NO_VECTOR, _NO_MATRIX, _NO_VECTOR, _NO_VECTOR, _NO_VECTOR,
                       _NO_VECTOR, _NO_INDEX, _NO_VECTOR)  # fmt: skip
        return (inv, float(self.tau_s), on.params, a.values, b.values, lo.values, cu.values,
                sc.values, ns.sorted, ns.table, *replay, B.data, R.data, B.L, self._theta(),
                sigma, lam, *horizon)  # fmt: skip

    def _online(
        self,
        y_tilde: np.ndarray,
        y_hat: np.ndarray,
        y_hat_raw: np.ndarray | None,
        learned: bool | None = None,
    ) -> Step:
        cfg, on, tau_s = self.config, self._on, self.tau_s
        assert on is not None and tau_s is not None  # online: calibration happened
        if learned is None:  # this sample's run of repeats (the fast path counted its own)
            learned = self._repeat_step(on, y_tilde)
        if on.compiled is None:
            on.compiled = _compiled_tests_apply(on, cfg)
            if on.compiled:
                assert on.cusum is not None and on.scale is not None
                on.u = np.zeros(cfg.m)
                on.params = pack_params(
                    (on.adaptive, on.adaptive_cusum, on.adaptive_lower), on.cusum, on.scale,
                    0 if on.replay is None else on.replay.W,
                )  # fmt: skip
        if on.compiled and y_hat_raw is None:
            # the common case in one compiled pass (module .online_tests): the same values
            return self._online_compiled(y_tilde, y_hat)
        if self._handover_R:
            self._handover(on)
        on.steps += 1
        fired: list[str] = []
        events: list[str] = ["repeats_learned"] if learned else []
        g_s, u, r, c_s = self._tests(y_tilde, y_hat, tau_s, fired)
        if on.horizon is not None:
            assert self._far is not None  # the horizon test has its forecasts
            far = self._far.get(self.k)
            if far is not None:
                g_h = on.horizon.statistic(y_tilde, y_hat, far)
                reported = "step" in fired or "cusum" in fired
                if on.horizon.update(g_h, reported):
                    fired.append("horizon")  # buffer-dependent: a resync overrules it
        # buffer-independent tests
        independent: list[str] = []
        if on.subspace is not None:
            assert on.subspace_tau is not None  # set with the subspace
            v = on.subspace.project(y_tilde)
            q = float(v @ v)
            if q > on.subspace_tau:
                independent.append("subspace")
            if on.subspace_mean is not None and on.subspace_mean.update(v)[0]:
                independent.append("subspace_mean")
            if on.subspace_cusum is not None:
                assert on.subspace_scores is not None  # set with the subspace CUSUM
                s_up, _ = on.subspace_cusum.update(on.subspace_scores(q))
                if s_up:
                    independent.append("subspace_cusum")
        if on.replay is not None:
            hit, _, _ = on.replay.update(y_tilde)
            if hit and not self._hold_allowed(on):  # an allowed hold is no replay (5.)
                independent.append("replay")
        moved = not on.all_active and bool(
            np.any(np.abs(r[~on.active]) > on.degenerate_tol)
        )  # fmt: skip
        if moved:
            independent.append("constant")
        if on.parity is not None:
            # a forecast test's alarm run begins (a plant's event or an attack's onset):
            # parity waits out the transient (module .parity, *Settle*)
            onset = self.consecutive_alarms == 0 and any(t != "lower" for t in fired)
            if onset and on.parity.settle_now():
                events.append("parity_settle")
            y_a = y_tilde if on.all_active else y_tilde[on.active]
            parity_alarm, relearn = on.parity.update(y_a, bool(fired or independent))
            if parity_alarm:
                independent.append("parity")
            if relearn:
                events.append("parity_relearn")
        fired += independent
        # what a resync must not overrule: the tests that do not depend on the buffer
        blocking = independent + (["lower"] if "lower" in fired else [])

        # quarantine: does the sample explain itself from the raw buffer? (module doc, 3.)
        resync = False
        if y_hat_raw is not None and self.consecutive_alarms > 0:
            g_raw, _, r_raw = self._statistic(y_tilde, y_hat_raw)
            level_held = False
            if cfg.resync_level:  # the previous measurement explains a level held (3b.)
                held = self._B_raw.newest().copy()
                g_held, _, r_held = self._statistic(y_tilde, held)
                level_held = g_held <= tau_s * c_s
                if g_held < g_raw:
                    y_hat_raw, g_raw, r_raw = held, g_held, r_held
            consistent = g_raw <= tau_s * c_s and not blocking
            self._consistent = self._consistent + 1 if consistent else 0
            # the consistent samples in a row that held a level, and the level they hold
            self._held = self._held + 1 if consistent and level_held else 0
            if self._held:
                self._level = r.copy() if self._held == 1 else self._level + r
            # an abrupt onset: the run's first sample fired the step test (its g_s above
            # resync_jump times the threshold) and this one holds its level (3c.):
            # re-synchronise now, not resync_after samples on
            jumped = (
                self._held == 1
                and self.consecutive_alarms == 1
                and cfg.resync_level
                and cfg.resync_jump > 0
                and self._jumped(tau_s * c_s * cfg.resync_jump)
            )
            if jumped or self._consistent >= cfg.resync_steps:
                resync = True
                self._B.copy_from(self._B_raw)
                stepped = jumped and self._stepped(tau_s * c_s * cfg.resync_jump)
                if (stepped or self._held >= cfg.resync_steps) and self._move_history(
                    self._level / self._held, self.consecutive_alarms, self._held
                ):  # a level change, not a trajectory: the window shows the new level
                    self.level_shifts += 1
                    events.append("level_shift")
                self._held = 0
                if on.cusum is not None:
                    on.cusum.reset()
                self.resyncs += 1
                self._consistent = 0
                events.append("resync")
                # the buffer-dependent tests are overruled, in their corrections too
                for t in fired:
                    if t not in blocking:
                        _overrule(on, t)
                fired = [t for t in fired if t in blocking]
                y_hat, r, g_s = y_hat_raw, r_raw, g_raw

        alarm = bool(fired)
        if alarm and "step" not in fired:
            on.handover_u += 1.0
        if on.parity is not None and self.consecutive_alarms and not alarm:
            # the run ended: on a level change its transient follows, else nothing does
            if "level_shift" not in events:
                on.parity.settle_cancel()
            elif on.parity.settle_commit():
                events.append("parity_settle")
        self.consecutive_alarms = self.consecutive_alarms + 1 if alarm else 0
        if not alarm:
            self._consistent = self._held = 0
        for t in fired:
            self.alarms_by_test[t] = self.alarms_by_test.get(t, 0) + 1
        if alarm:
            self.last_alarm_k = self.k
            self._push(y_hat, y_tilde)  # protected buffer: the forecast stands in
            estimate = y_hat
        elif resync and cfg.resync_level:
            self._push(y_tilde, y_tilde)  # B is the raw ring again, this sample too (3b.)
            estimate = y_tilde
        else:
            self._push_blend(y_tilde, y_hat)  # line 12
            estimate = y_tilde
            if not resync:  # the resync step's residual is against the raw forecast
                self._track(r, g_s, u, y_tilde)
        if on.scale is not None:
            on.scale.update(g_s)
        step = Step(self.k, Phase.ONLINE, y_tilde, y_hat, r, g_s, tau_s * c_s, alarm, estimate,
                    False, tuple(fired), tuple(events))  # fmt: skip
        if moved:
            # a set-aside channel moved: calibrate again with it (module doc, 4.)
            self.recalibrate()
            step = replace(step, events=(*step.events, "recalibrate"))
        elif not alarm and (on.steps + self._stagger) % 100 == 0 and self._low_due():
            step = self._recalibrated_low(step)
        return step

    def _low_due(self) -> bool:
        """Module doc, 9.: the step correction sits at its floor with implausibly few alarms
        for its rate (:func:`fmguard.engine.adaptive.held_low` at :data:`RECAL_P`), no test
        has alarmed for ``T_c`` steps (not while an attack another test flags is under way:
        a freeze, a noise removal) nor held its samples longer than calibration did (a
        freeze the learned allowance of 5. lets pass), and the stream has automatic
        recalibrations left (``recalibrate_low``)."""
        cfg = self.config
        return (
            self.low_recalibrations < cfg.recalibrate_low
            and self.k - self.last_alarm_k >= cfg.calibration_length
            and self._on is not None
            and self.k - self._on.last_hold_k >= cfg.calibration_length
            and held_low(self._on.adaptive, RECAL_P)
        )

    def _recalibrated_low(self, step: Step) -> Step:
        """Calibrate again from the next sample (module doc, 9.): ``step`` with the event.

        The parity test, where on, is carried over to the new calibration if it keeps the
        same active channels: its constraints are between the measurements themselves, which
        a residual covariance fitted on a louder window does not change (a recalibration
        the operator asks for, or a set-aside channel's move, starts it over)."""
        on = self._on
        carry = None if on is None or on.parity is None else (on.active.copy(), on.parity)
        self.low_recalibrations += 1
        self.recalibrate()
        self._parity_carry = carry
        return replace(step, events=(*step.events, "recalibrate"))

    def _handover(self, on: _Online) -> None:
        """The budget handover (module doc, 8.): the step correction's rate for this step,
        ``alpha_step + max(0, R - u_hat)``, ``R`` the shares of :data:`HANDED_OVER` and
        ``u_hat = (N_0 R + u) / (N_0 + n)`` over the ``n`` online steps so far, ``u`` of
        them alarmed by another test and not by ``step``, with the prior ``N_0 R =``
        :data:`HANDOVER_PRIOR` (alarms at rate ``R`` before any is counted). Run before each
        online step's tests (both paths) with ``n`` the online steps counted so far, so a
        snapshot adds only ``u``."""
        a = on.adaptive
        if a is None:
            return
        R = self._handover_R
        # on.steps: the online steps before this one (counted as each starts)
        alpha = self._handover_base + max(
            0.0, R - (HANDOVER_PRIOR + on.handover_u) / (self._handover_N0 + on.steps)
        )
        a.alpha = alpha
        if on.params is not None:
            on.params[0] = alpha

    @property
    def step_rate(self) -> float | None:
        """The rate the step test's correction runs at now: its share of ``alpha_s``, plus
        what the budget handover gives it (module doc, 8.); None before it is online."""
        on = self._on
        if on is None or on.adaptive is None:
            return None
        return on.adaptive.alpha

    def _jumped(self, limit: float) -> bool:
        """The alarm run's first sample (the newest in the raw ring, read at the run's second
        step) was abrupt: its one-step residual against the forecast that stands in ``B`` for
        it (what was tested) has ``g > limit`` (module doc, 3c.)."""
        if self._B_raw.n < 2:
            return False
        g, _, _ = self._statistic(self._B_raw.newest(), self._B.newest())
        return bool(g > limit)

    def _stepped(self, limit: float) -> bool:
        """The alarm run's first sample moved from the sample before it by more than the
        step test allows: ``g`` of ``y[k] - y[k-1]`` above ``limit`` (read at the run's
        second step, as :meth:`_jumped`). An abrupt onset moves the history at its resync
        only where this holds too (module doc, 3c.), since 2026-12-24: on a fast-moving
        feed (``experiments/feed_pathologies.py``, ``jitter`` at seed 1) a forecaster's
        surprise at a sample that had moved no more than the plant moves per step was taken
        as a level change, the history was moved by one sample's residual, the moved window
        surprised the forecaster again, and 100 such moves in 150 s put the step correction
        at its cap (3.3x alpha_s over 15 minutes)."""
        R = self._B_raw
        if R.n < 2:
            return False
        g, _, _ = self._statistic(R.newest(), R.data[:, (R.head - 2) % R.L])
        return bool(g > limit)

    def _move_history(self, d: np.ndarray, run: int, n: int) -> bool:
        """At a resync (module doc, 3b.): add ``d``, the mean residual of the self-consistent
        samples against ``B``'s forecasts, to the values of the re-synchronised ``B`` older than the
        alarm run's ``run`` samples, on the channels where ``d`` stands out of their noise
        (``|d_i| > 3 sd_i / sqrt(n)``, ``n`` the held samples averaged, ``sd_i`` from
        ``sigma_hat``; active channels only), so the forecaster's window shows the plant at
        its new level instead of a jump; whether anything moved. (The residuals against
        ``B``'s forecasts, forecasts of forecasts while the run lasts, not the jump in the
        measurements, the mean of the held samples minus that of the ``resync_after`` before
        the run: measured with that instead, ``cstr`` ran at 5.4x alpha_s = 0.001 over 3
        minutes against 4.3x, the water network switching every 30 s at 2.6x against 2.2x,
        the other plants and variants the same or within 0.1x.)"""
        on, B = self._on, self._B
        assert on is not None and self.sigma_hat is not None  # online: calibration happened
        older = B.n - run
        if older <= 0:
            return False
        sd = np.full(self.m, np.inf)
        sd[on.active] = np.sqrt(np.diag(self.sigma_hat))
        move = np.abs(d) > LEVEL_Z * sd / np.sqrt(max(1, n))
        if not move.any():
            return False
        shift = np.where(move, d, 0.0)[:, None]
        L, h = B.L, B.head
        at = np.arange(h + L - B.n, h + L - run) % L  # ring positions, oldest first
        # both rings (each stores a value twice, module .buffer): a later resync copies the
        # raw ring again, which must not bring the jump back
        for ring in (B, self._B_raw):
            ring.data[:, at] += shift
            ring.data[:, at + L] += shift
        return True

    def _calibration_spike(
        self, r: np.ndarray, y: np.ndarray, y_hat_raw: np.ndarray | None
    ) -> np.ndarray | None:
        """Module doc, 10.: the channels on which calibration residual ``r`` (the newest
        of the window, of sample ``y``) is a spike (:class:`GuardBounds`), None where it is
        none, the guard is off, or fewer than :data:`CAL_GUARD_MIN` residuals came before
        it. Up to ``resync_after`` spikes in a row are a burst of bad data, protected, and
        so is a frame of one repeated value up to ``L`` samples (:meth:`_frame_held`); one
        more makes the run a step of the plant: its samples go back into ``B`` as measured,
        their residuals after the first become those against the raw buffer's forecasts
        (``y_hat_raw``, which the batch forecasts beside ``B``'s while a run lasts: what the
        window would have held without the guard; voided where the caller gave none), and
        the guard waits for a sample that is no spike."""
        cfg, n = self.config, len(self._r)
        if self.paper or not cfg.calibration_guard or n <= CAL_GUARD_MIN:
            return None
        if self._cal_robust is None or (n - 1) & (n - 2) == 0:  # as the window doubles
            out = _positions(self._cal_void, n - 1) | _positions(self._cal_spikes, n - 1)
            self._cal_robust = guard_bounds(np.asarray(self._r[:-1])[~out])
        g = self._cal_robust
        stat, spiked = g.judge(r)
        if spiked is None or self._cal_run < 0:
            g.peak = max(g.peak, stat)  # the window's largest ordinary statistic
            if spiked is None:
                self._cal_run, self._cal_raw = 0, []  # a run that ended was a burst
            return None
        raw = (n - 1, None if y_hat_raw is None else y - y_hat_raw)
        if self._cal_run < self._burst_max or (
            self._cal_run < cfg.L and self._frame_held(y, spiked)
        ):
            if self._cal_run:
                self._cal_raw.append(raw)
            self._cal_run += 1
            self._cal_spikes.append(n - 1)
            return spiked
        # one spike more than a burst: the run was a step's onset, taken as measured
        self._cal_raw.append(raw)
        self._readmit_run()
        return None

    @property
    def _burst_max(self) -> int:
        """Module doc, 10.: the most spikes in a row the guard takes as a burst of bad data
        (``resync_after``, at least 1), beyond which only a frame is one."""
        return max(1, self.config.resync_steps)

    def _frame_held(self, y: np.ndarray, spiked: np.ndarray) -> bool:
        """Module doc, 10.: ``y`` repeats the previous measurement exactly on the channels
        it is a spike on (a dropout the historian filled with zeros or a sentinel value,
        sample after sample), so a run of spikes goes on as one burst of bad data."""
        last = self._B_raw.newest()
        return bool(np.array_equal(y[spiked], last[spiked]))

    def _readmit_run(self) -> None:
        """Module doc, 10.: the guard's current run of spikes was a step of the plant: its
        samples go back into ``B`` as measured and their residuals after the first become
        the raw forecasts' (voided where none was given)."""
        run, g = self._cal_run, self._cal_robust
        assert g is not None and run > 0  # a run: the guard has its bounds
        self._B.copy_newest(self._B_raw, run)
        self.ahead = None
        for at in self._cal_spikes[-run:]:
            g.peak = max(g.peak, g.judge(self._r[at])[0])
        del self._cal_spikes[-run:]
        for at, r_raw in self._cal_raw:
            if r_raw is None:
                self._cal_void.append(at)
                continue
            if at in self._r_h_at:  # the revision of the raw forecast
                j = self._r_h_at.index(at)
                self._r_h[j] = self._r_h[j] + self._r[at] - r_raw
            self._r[at] = r_raw
        self._cal_run, self._cal_raw = -1, []

    def _guard_look_back(self, R: np.ndarray, Y: np.ndarray) -> None:
        """Module doc, 10.: the window's first :data:`CAL_GUARD_MIN` residuals (of ``R``,
        measurements ``Y``) came before the guard had a bound, and a spike among them (or
        at the warmup's end) also raised the residuals after it, the forecaster's echo of
        it; they are judged at the fit, against the bound of the residuals more than ``L``
        after them (where there are :data:`CAL_GUARD_MIN` of those). Each spike there that
        is not a step's onset (a measurement that jumped beyond the bound and whose next
        sample holds it) is marked, and the ``L`` residuals after it are voided (made with
        it in the context, or by a forecaster still echoing a spike of the warmup's end);
        where the spike is among the first ``L`` and an echo of the warmup's end
        (:meth:`_echo_of_warmup`), the residuals before it are too.
        Judged online at ``2 CAL_GUARD_MIN + L`` residuals instead, against only 64 after
        them, the feed that saturates (``experiments/feed_pathologies.py``, ``clipping`` at
        seed 0) had two false spikes and 100 residuals voided (0.63 -> 0.47x alpha_s)."""
        L, m0 = self.config.L, CAL_GUARD_MIN
        if self.paper or not self.config.calibration_guard or R.shape[0] < 2 * m0 + L:
            return
        n = R.shape[0]
        later = ~(_positions(self._cal_spikes, n) | _positions(self._cal_void, n))
        later[: m0 + L] = False
        g = guard_bounds(R[later])
        after = -1
        for i in range(m0):
            if i <= after:
                continue
            c = g.judge(R[i])[1]
            if c is None:
                continue
            after = end = i
            if i:  # the first residual has no sample before it here: no step's onset
                jumped = np.abs(Y[i, c] - Y[i - 1, c]) * g.inv_sd[c] > g.z1
                held = np.abs(Y[i + 1, c] - Y[i, c]) < np.abs(Y[i + 1, c] - Y[i - 1, c])
                if (jumped & held).any():
                    frame = self._frame_end(Y, i, c, g)
                    if frame is None:
                        after = i + L
                        continue  # a step's onset (and its catch-up): taken as measured
                    end = frame
            after = end + L  # a frame of bad data: voided with the L after its end
            self._cal_spikes.append(i)
            self._cal_void.extend(range(i + 1, end + L + 1))
            if i and i < L and self._echo_of_warmup(R, Y, i, c, g):
                self._cal_void.extend(range(i))  # in the same context as the spike

    def _frame_end(self, Y: np.ndarray, i: int, c: np.ndarray, g: GuardBounds) -> int | None:
        """Module doc, 10.: the last sample of the frame look-back spike ``i`` opens (its
        measurement repeated exactly on its channels ``c``, then left by a jump beyond the
        one-channel bound within ``L`` samples: a dropout filled with zeros or a sentinel),
        or None where it is no such frame (a step's onset)."""
        n, L = Y.shape[0], self.config.L
        end = i
        while end + 1 < n and end - i < L and np.array_equal(Y[end + 1, c], Y[i, c]):
            end += 1
        if end == i or end + 1 >= n or end - i >= L:
            return None
        back = np.abs(Y[end + 1, c] - Y[end, c]) * g.inv_sd[c] > g.z1
        return end if bool(back.any()) else None

    @staticmethod
    def _echo_of_warmup(
        R: np.ndarray, Y: np.ndarray, i: int, c: np.ndarray, g: GuardBounds
    ) -> bool:
        """Module doc, 10.: look-back spike ``i`` (its channels ``c``) is the forecast's, not
        the measurement's (it moved less than half its residual), and no measurement of the
        window up to it jumped beyond the one-channel bound: an echo of the warmup's end."""
        if not np.all(np.abs(Y[i, c] - Y[i - 1, c]) < 0.5 * np.abs(R[i, c])):
            return False
        moves = np.abs(np.diff(Y[: i + 1, c], axis=0)) * g.inv_sd[c]
        return not bool((moves > g.z1).any())

    def _repeats_last(self, y: np.ndarray) -> bool:
        """``y`` equals the previous measurement exactly, on every channel (the first
        channel first: on every online step, and almost always the answer)."""
        if not self._B_raw.n:
            return False
        last = self._B_raw.newest()
        return bool(y[0] == last[0]) and bool(np.array_equal(y, last))

    def _repeat_allowance(self, on: _Online) -> int:
        """The longest run of exact repeats calibration (or the operator's
        ``repeat_allowance``) says is no evidence for ``lower`` (module doc, 5.)."""
        return max(2 * on.repeats, self.config.repeat_allowance)

    def _repeat_allowed(self, on: _Online) -> int:
        """:meth:`_repeat_allowance`, or the learned allowance where it is longer."""
        return max(self._repeat_allowance(on), on.learned_repeats)

    def _hold_allowed(self, on: _Online) -> bool:
        """This sample is inside a run of exact repeats no longer than :meth:`_repeat_allowed`:
        no evidence for ``lower`` or ``replay`` (module doc, 5.)."""
        return 0 < on.repeat_run <= self._repeat_allowed(on)

    def _repeat_step(self, on: _Online, y: np.ndarray) -> bool:
        """Count this online sample's run of exact repeats (before the tests read it) and
        learn from the holds that end (module doc, 5.); True where the allowance grew at
        this sample (event ``repeats_learned``; the Python tests from then on)."""
        cfg = self.config
        if self._repeats_last(y):
            on.repeat_run += 1
            if on.repeat_run > self._repeat_allowance(on):
                on.last_hold_k = self.k
            return False
        run, on.repeat_run = on.repeat_run, 0
        if not cfg.repeat_learn or run <= self._repeat_allowed(on):
            return False
        on.hold_episodes += 1
        on.hold_longest = max(on.hold_longest, run)
        learned = min(2 * on.hold_longest, REPEAT_LEARN_CAP * cfg.calibration_length)
        if on.hold_episodes < cfg.repeat_learn or learned <= on.learned_repeats:
            return False
        on.learned_repeats = learned
        on.compiled, on.kargs = False, None  # the allowance is the Python tests' (compiled: none)
        return True

    def _track(self, r: np.ndarray, g_s: float, u: np.ndarray, y: np.ndarray) -> None:
        on = self._on
        assert on is not None
        if on.tracker is None:
            return
        on.tracker.update(r if on.all_active else r[on.active], g_s, u)
        if on.subspace is not None:
            on.subspace.track(y, _SUBSPACE_LAM)
        self._check_mismatch()

    def _check_mismatch(self) -> None:
        """Every 100 online steps (at the steps :attr:`stagger` puts them on):
        ``mismatch = tr(sigma_cal^-1 sigma_now) / m`` (status' ``calibration_mismatch``, and
        the lower CUSUM's reference)."""
        on = self._on
        assert on is not None and on.tracker is not None
        if (on.steps + self._stagger) % 100 == 0 and on.sigma_cal is not None:
            on.mismatch = float(np.trace(np.linalg.solve(on.sigma_cal, on.tracker.sigma)))
            on.mismatch /= on.sigma_cal.shape[0]

    def skip(self, y_hat: np.ndarray | None = None) -> Step:
        """A missing sample ``k``: the forecast stands in the buffer (one value per step).

        Nothing is tested and no calibration residual is collected. In warmup, where there is
        no forecast yet, the last buffered value is repeated (or nothing, if the buffer is
        empty, so warmup simply lasts longer).
        """
        y_hat = self._check("y_hat", y_hat)
        phase = self.phase
        if self._on is not None and self._on.parity is not None:
            self._on.parity.gap()
        stand_in = y_hat if y_hat is not None else self.last_buffered
        if stand_in is not None:  # else nothing to stand in: warmup lasts one sample longer
            self.k += 1
            self._push(stand_in)
        return Step(self.k, phase, None, y_hat, None, None, self.tau_s, False, y_hat, missing=True)

    def step(self, y_tilde: np.ndarray, forecaster) -> Step:
        """Forecast from this detector's own context(s), then :meth:`update` (single stream)."""
        if not self.needs_forecast:
            return self.update(y_tilde, None)
        h = self.horizon
        if self.needs_raw_forecast:
            both = np.concatenate([self.context_view(), self.raw_context_view()])
            point = forecaster.forecast(both, horizon=h).point
            if h > 1:
                self.note_far(point[: self.m, h - 1])
            return self.update(y_tilde, point[: self.m, 0], point[self.m :, 0])
        point = forecaster.forecast(self.context(), horizon=h).point  # one [m, n] block
        if h > 1:
            self.note_far(point[:, h - 1])
        return self.update(y_tilde, point[:, 0])

    # ------------------------------------------------------------------ calibration
    def _finish_calibration(self) -> None:
        """Lines 6-7 on the first ``T_c`` residuals of the window (more were collected
        where the fit was held, :attr:`hold_calibration`: the thresholds do not depend on
        when the fit ran); the measurements since, the newest included, seed what follows
        the stream in time (the replay fingerprint's ring, a set-aside channel's level)."""
        T_c = self.config.calibration_length
        if self._cal_run > self._burst_max:
            self._readmit_run()  # a run the window ended inside: longer than a resync, a step
        Y_all = np.asarray(self._y)
        R = np.asarray(self._r[:T_c])
        kept = [(d, at) for d, at in zip(self._r_h, self._r_h_at, strict=True) if at < T_c]
        D = np.asarray([d for d, _ in kept]).reshape(-1, self.m)
        R_1 = R[[at for _, at in kept]].reshape(-1, self.m)  # the same samples' residuals
        self._guard_look_back(R, Y_all[:T_c])
        spikes = _positions(self._cal_spikes, R.shape[0])
        void = _positions(self._cal_void, R.shape[0])
        self._clear_window()
        if self.paper:
            self._calibrate_paper(R)
        else:
            self._calibrate(R, Y_all[:T_c], Y_all, (D, R_1), (spikes, void))

    def _calibrate_paper(self, R: np.ndarray) -> None:
        # line 7: sigma_hat = 1/(T_c - 1) sum r r'
        sigma_hat = sample_covariance(R)
        if not np.all(np.isfinite(sigma_hat)) or np.linalg.cond(sigma_hat) > 1e12:
            # a constant or perfectly forecast channel: the test would be meaningless, so
            # calibration starts over on the next window and the reason is reported
            self.calibration_error = (
                f"sigma_hat ill-conditioned (cond={np.linalg.cond(sigma_hat):.3g}) at k={self.k}: "
                "a constant or perfectly forecast channel? calibration restarted"
            )
            return
        self.calibration_error = None
        self.sigma_hat = sigma_hat
        self.sigma_hat_inv = np.linalg.inv(sigma_hat)
        # line 7: tau_s via Proposition 1 (or its exact finite-sample form)
        self.tau_s = self.config.tau_s

    def _calibrate(
        self, R: np.ndarray, Y: np.ndarray, Y_recent: np.ndarray | None = None,
        horizon: tuple[np.ndarray, np.ndarray] | None = None,
        guarded: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:  # fmt: skip
        cfg = self.config
        Y_recent = Y if Y_recent is None else Y_recent
        on = _Online()
        n = R.shape[0]
        rms_r = np.sqrt(np.mean(R * R, axis=0))
        scale = 1.0 + np.max(np.abs(Y), axis=0)
        on.active = rms_r > 1e-9 * scale
        tol = 1e-6 * scale
        # held channels (sample-and-hold, valve positions) leave the per-step statistic where
        # another channel stays in it; line 12 writes them as measured (module doc, 7.)
        held = held_channels(Y)
        on.theta = np.where(held, 1.0, cfg.theta)
        out = held & on.active
        if out.any() and (on.active & ~out).any():
            on.held = out
            on.active = on.active & ~out
            tol[out] = np.inf  # not set aside as constant: their moves are no alarm
        on.all_active = bool(on.active.all())
        on.degenerate_tol = tol[~on.active]
        self.calibration_error = None
        if not on.active.any():
            # every channel forecast exactly: only the ``constant`` test can fire
            self.sigma_hat = np.zeros((0, 0))
            self.sigma_hat_inv = np.zeros((0, 0))
            self.tau_s = float("inf")
            on.off = {t: "every channel is constant or forecast exactly" for t in TESTS}
            self._on = on
            return
        Ra = R[:, on.active]
        ma = Ra.shape[1]
        # module doc, 10.: the guard's voided residuals are left out of every covariance fit
        # and of the scores, and a sample it protected where it alone would set the
        # threshold (its score beyond CAL_GUARD_GROSS times the threshold of the others)
        spikes, void = guarded or (np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))
        fit = ~void
        if spikes.any():
            first = cross_fitted_scores(Ra, fit & ~spikes)
            tau_bulk = self._calibrated_threshold(first[fit & ~spikes], ma, "step", on)
            fit &= ~(spikes & (first > CAL_GUARD_GROSS * tau_bulk))
        self.calibration_spikes = int(np.count_nonzero(spikes & ~fit))
        sigma_hat, _ = ledoit_wolf(Ra[fit])
        scores_all = cross_fitted_scores(Ra, fit)
        scores = scores_all[fit]  # the threshold is the bulk's: a spike alarms online
        self.tau_s = self._calibrated_threshold(scores, ma, "step", on)
        self.sigma_hat = sigma_hat
        self.sigma_hat_inv = np.linalg.inv(sigma_hat)
        on.sigma_cal = sigma_hat
        repeat = np.zeros(n, dtype=bool)
        repeat[1:] = np.all(Y[1:] == Y[:-1], axis=1)
        on.repeats = longest_run(repeat[1:])
        # the CUSUMs' reference: where calibration mostly held its value, the scores of the
        # samples that moved (a reference of ties at zero ranks every moving sample at its
        # top: module doc, 5.)
        held = repeat.mean() > HELD_FRACTION
        moved = scores_all[fit & ~repeat] if held else scores
        on.scores = NormalScores(moved if moved.size else scores)
        if cfg.scale_halflife:
            on.scale = LocalScale.from_scores(scores, self.tau_s, cfg.scale_halflife)
        tests = set(cfg.tests or ())
        if "horizon" in tests:
            empty = np.zeros((0, self.m))
            D, R_1 = horizon or (empty, empty)
            self._calibrate_horizon(on, D, R_1, Y, sigma_hat)
        if held and moved.size < MIN_MOVING:
            for t in ("cusum", "lower"):
                if t in tests:
                    on.off[t] = (
                        f"the sample vector repeated exactly on {n - moved.size} of {n} "
                        f"calibration samples: {moved.size} that moved are too few "
                        f"(< {MIN_MOVING}) for the CUSUMs' reference"
                    )
        elif "cusum" in tests or "lower" in tests:
            # the calibration scores are in time order: their serial correlation sizes v
            on.cusum = _cusum(moved.size, cfg, tests, long_run_factor(on.scores.many(moved)))
        guard = guard_for(cfg.alpha("step"), ma, scores, self.tau_s)
        _attach_corrections(on, cfg, tests, {}, guard)
        if cfg.track_halflife:
            on.tracker = CovarianceTracker(sigma_hat, cfg.track_halflife)
        d = np.ones(self.m)
        d[on.active] = np.sqrt(np.diag(sigma_hat))
        d[~on.active] = scale[~on.active]
        if n < MIN_STRUCTURE:
            for t in ("subspace", "subspace_mean", "subspace_cusum"):
                if t in tests:
                    on.off[t] = f"T_c={n} < {MIN_STRUCTURE}: too few samples to learn it"
            tests -= {"subspace", "subspace_mean", "subspace_cusum"}
        if n < MIN_REPLAY and "replay" in tests:
            on.off["replay"] = f"T_c={n} < {MIN_REPLAY}: too few samples to learn it"
            tests.discard("replay")
        sub_tests = {"subspace", "subspace_mean", "subspace_cusum"} & tests
        if sub_tests:
            sub, q_scores, why = Subspace.fit(Y[:, on.active], d[on.active])
            if sub is None:
                assert why is not None  # Subspace.fit: (None, None, reason) when off
                for t in sub_tests:
                    on.off[t] = why
            else:
                assert q_scores is not None  # Subspace.fit: (subspace, scores, None)
                full = Subspace(np.zeros(self.m), d, np.zeros((self.m, sub.q)), sub.var)
                full.mu[on.active] = sub.mu
                full.mu[~on.active] = Y_recent[-1, ~on.active]
                full.P[on.active] = sub.P
                on.subspace = full
                on.subspace_tau = empirical_threshold(q_scores, cfg.alpha("subspace"))
                if "subspace_mean" in tests:
                    on.subspace_mean = WindowMean(
                        sub.q, SUBSPACE_WINDOW, sub.var, cfg.alpha("subspace_mean")
                    )
                if "subspace_cusum" in tests:
                    on.subspace_scores = NormalScores(q_scores)
                    on.subspace_cusum = Cusum(n, cfg.cusum_kappa, cfg.alpha("subspace_cusum"),
                                              None)  # fmt: skip
        if "parity" in tests:
            carried, self._parity_carry = self._parity_carry, None
            if carried is not None and np.array_equal(carried[0], on.active):
                on.parity = carried[1]  # a low-rate recalibration: the constraints still hold
                on.parity.gap()
            else:
                on.parity = _parity(cfg, int(on.active.sum()))
        if "replay" in tests:
            eps = 1e-2
            # the holds (exact repeats of the previous vector) left out: online, a hold up to
            # twice calibration's longest is no replay (module doc, 5.), so one communication
            # outage held in the window does not turn the fingerprint off for good; a window
            # that mostly held keeps them (its few moves measure nothing: a univariate feed
            # with 2 of 500 that moved had its fingerprint on and fire at a noisy stretch)
            Y_p0 = Y if held else Y[~repeat]
            p0 = ReplayFingerprint.near_match_rate(Y_p0, d, cfg.replay_history, eps)
            if p0 > 1e-3:
                on.off["replay"] = f"samples repeat in calibration (near-match rate {p0:.2g})"
            else:
                on.replay = ReplayFingerprint(d, cfg.replay_history, cfg.replay_window, eps)
                for y in Y_recent[-cfg.replay_history :]:
                    on.replay.update(y)
                on.replay.reset()
        self._on = on
        self.stagger = self._stagger

    def _calibrated_threshold(self, scores: np.ndarray, ma: int, test: str, on: _Online) -> float:
        """The threshold of ``test`` from its ``n`` cross-fitted calibration ``scores`` on
        ``ma`` channels: the ``empirical`` one (conformal or GPD) never below the ``exact`` F
        value, the ``exact`` value alone from fewer than :data:`MIN_EMPIRICAL` scores, or the
        configured parametric kind."""
        cfg, n = self.config, scores.size
        alpha = cfg.alpha(test)
        tau_floor = threshold("exact", ma, alpha, n)
        if cfg.threshold == "empirical" and n >= MIN_EMPIRICAL:
            return max(empirical_threshold(scores, alpha), tau_floor)
        if cfg.threshold == "empirical":
            # too few scores for a tail: the exact F value
            key = "empirical" if test == "step" else f"{test}_empirical"
            on.off[key] = f"T_c={n} < {MIN_EMPIRICAL}: the exact threshold is used"
            return tau_floor
        return threshold(cfg.threshold_kind, ma, alpha, n)

    def _calibrate_horizon(
        self, on: _Online, D: np.ndarray, R_1: np.ndarray, Y: np.ndarray, sigma_hat: np.ndarray
    ) -> None:
        """The horizon test (:mod:`.horizon`) from calibration's forecast revisions ``D``
        and one-step residuals ``R_1`` (one row per calibration sample whose forecast ``h``
        steps back existed), on the active channels that do not hold their value (``Y``:
        calibration's measurements; ``sigma_hat`` on the active channels, for the clip):
        the shrunk covariance, the threshold of the cross-fitted scores, its own local scale
        and online correction."""
        cfg = self.config
        held = held_channels(Y) if len(Y) > 1 else on.active
        channels = on.active & ~held
        clip = np.full(2 * self.m, np.inf)
        clip[: self.m][on.active] = HORIZON_CLIP * np.sqrt(np.diag(sigma_hat))
        clip[self.m :] = revision_bound(D)
        Ra = (D + np.clip(R_1, -clip[: self.m], clip[: self.m]))[:, channels]
        n, ma = Ra.shape
        if ma == 0:
            on.off["horizon"] = "every active channel holds its value (sample-and-hold, counts)"
            return
        if n < cfg.horizon * ma or n <= FOLDS + 1:
            # consecutive h-step residuals share h - 1 steps: about n / h independent ones,
            # fewer than the channels leave sigma_h to the shrinkage and its tail unknown
            on.off["horizon"] = (
                f"{n} {cfg.horizon}-step residuals in calibration hold about {n // cfg.horizon}"
                f" independent ones for {ma} channels: too few (T_c > {cfg.horizon * ma})"
            )
            return
        sigma, _ = ledoit_wolf(Ra)
        scores = cross_fitted_scores(Ra)
        tau = self._calibrated_threshold(scores, ma, "horizon", on)
        scale = None
        if cfg.horizon_halflife:
            scale = LocalScale.from_scores(scores, tau, cfg.horizon_halflife)
        guard = guard_for(cfg.alpha("horizon"), ma, scores, tau)
        adaptive = _adaptive(cfg, "horizon", None, ma, guard) if cfg.adapt_rate else None
        on.horizon = HorizonTest(np.linalg.inv(sigma), tau, cfg.horizon, clip, scale, adaptive,
                                 None if channels.all() else np.flatnonzero(channels))  # fmt: skip

    @property
    def stagger(self) -> int:
        """The phase of this stream's periodic work (default 0): the mismatch check every
        100 online steps, the tracker's refresh every ``refresh`` updates and the replay
        fingerprint's choice of lead channels every ``replay_history`` steps fall on the
        steps ``n`` with ``(n + stagger) % period == 0`` (the ring position ``stagger % H``
        for the leads). Streams that came online together would otherwise do all of it in
        the same round: at S = 100 the round where the three coincide took 12-15 ms of
        steps against 3.5 (:mod:`fmguard.runtime.streams` sets it from the stream id). It
        moves when the mismatch (the lower CUSUM's reference) is recomputed and when the
        inverse is refreshed (round-off only), never what a test computes from them; it
        is not part of a snapshot (the runtime sets it again after a restore)."""
        return self._stagger

    @stagger.setter
    def stagger(self, value: int) -> None:
        self._stagger = int(value)
        on = self._on
        if on is None:
            return
        if on.tracker is not None:
            on.tracker.offset = self._stagger % on.tracker.refresh
        if on.replay is not None:
            on.replay.lead_at = self._stagger % on.replay.H

    @property
    def degenerate_channels(self) -> list[int]:
        """Channels set aside at calibration (constant or forecast exactly), by index."""
        on = self._on
        if on is None:
            return []
        held = on.held if on.held.size else np.zeros(self.m, dtype=bool)
        return [int(i) for i in np.flatnonzero(~on.active & ~held)]

    @property
    def held_channels(self) -> list[int]:
        """Channels that held their value on most of calibration's samples and that the
        per-step statistic leaves out (module doc, 7.), by index."""
        if self._on is None:
            return []
        return [int(i) for i in np.flatnonzero(self._on.held)]

    @property
    def tests_off(self) -> dict[str, str]:
        """Tests of the configuration that calibration turned off, with the reason (and
        ``parity`` while it learns: its progress)."""
        if self._on is None:
            return {}
        off = dict(self._on.off)
        parity = self._on.parity
        if parity is not None and parity.phase != "testing":
            off["parity"] = parity.progress
        return off

    @property
    def parity_status(self) -> str | None:
        """What the parity test is doing (:attr:`fmguard.engine.parity.Parity.progress`);
        None where it is not configured or calibration has not happened yet."""
        on = self._on
        return None if on is None or on.parity is None else on.parity.progress

    @property
    def local_scale(self) -> float:
        """``s`` of :mod:`.scale`: the factor on the upper-tail tests' threshold (1: off)."""
        on = self._on
        return 1.0 if on is None or on.scale is None else on.scale.s

    @property
    def threshold_factor(self) -> float:
        """``c`` of :mod:`.adaptive`: the online correction on the step threshold (1: none)."""
        return 1.0 if self._on is None else factor(self._on.adaptive)

    @property
    def cusum_factor(self) -> float:
        """The same correction on the upper CUSUM's threshold ``h`` (1: none)."""
        return 1.0 if self._on is None else factor(self._on.adaptive_cusum)

    @property
    def lower_factor(self) -> float:
        """The same correction on the lower CUSUM's threshold (1: none)."""
        return 1.0 if self._on is None else factor(self._on.adaptive_lower)

    @property
    def horizon_factor(self) -> float:
        """The same correction on the horizon test's threshold (1: none, :mod:`.horizon`)."""
        on = self._on
        return 1.0 if on is None or on.horizon is None else factor(on.horizon.adaptive)

    @property
    def warm_started(self) -> list[str]:
        """The tests whose threshold correction engaged its warm start (:mod:`.adaptive`:
        their alarms came implausibly often for their rate: the calibration window misjudged
        the feed's tail, and the correction learns faster for a while)."""
        on = self._on
        if on is None:
            return []
        return [name for name, a in _corrections(on) if a is not None and a.t0 > 0]

    @property
    def held_low(self) -> list[str]:
        """The floored tests (``step``, ``horizon``) whose correction sits at its floor with
        implausibly few alarms for its rate (:func:`fmguard.engine.adaptive.held_low`): the
        calibration window was louder than what followed, and the test runs below its rate
        (reported in status as a warning; module doc, 6. and 8.)."""
        on = self._on
        if on is None:
            return []
        return [name for name, a in _corrections(on) if name in FLOORED and held_low(a)]

    @property
    def learned_repeats(self) -> int:
        """The run of exact repeats the stream learned is no evidence for ``lower``, from the
        holds that ended online (``repeat_learn``, module doc, 5.; 0: none learned)."""
        return 0 if self._on is None else self._on.learned_repeats

    @property
    def calibration_mismatch(self) -> float:
        """``tr(sigma_cal^-1 sigma_now) / m``: ~1 while the plant looks like its calibration
        window; well above 1 when the window was quieter than what followed (reported)."""
        return 1.0 if self._on is None else self._on.mismatch

    def recalibrate(self) -> None:
        """Start a new calibration window from the next sample; the buffer is kept."""
        self.sigma_hat = None
        self.sigma_hat_inv = None
        self.tau_s = None
        self.consecutive_alarms = 0
        self._consistent = self._held = 0
        self._on = None
        self._parity_carry = None
        self._clear_window()
        self.ahead = None
        if not self.paper:  # calibrate on measurements, not on quarantine forecasts
            self._B.copy_from(self._B_raw)

    def _clear_window(self) -> None:
        """Forget the calibration window's samples (fitted, or a recalibration)."""
        self._r.clear()
        self._y.clear()
        self._r_h.clear()
        self._r_h_at.clear()
        self._cal_robust = None
        self._cal_spikes.clear()
        self._cal_void.clear()
        self._cal_run = 0
        self._cal_raw = []

    @property
    def calibration_progress(self) -> int:
        """Residuals collected so far in the current calibration window."""
        return len(self._r)

    def fit_calibration(self) -> bool:
        """Lines 6-7 now, on a window that is complete but whose fit was held
        (:attr:`hold_calibration`, which the caller releases); returns whether it ran (not
        when the window is not complete: a failed step, a recalibration since)."""
        if self.sigma_hat is not None or len(self._r) < self.config.calibration_length:
            return False
        self._finish_calibration()
        return True

    @property
    def calibration_due(self) -> bool:
        """Whether the next sample's step fits the calibration (lines 6-7: the window is
        complete with it, or was already and the fit is held): the one step of a stream
        that costs milliseconds, which a caller stepping many streams may spread
        (:attr:`hold_calibration`)."""
        cfg = self.config  # per round for every stream: online ones answer at the first test
        T_w = cfg.T_w
        assert T_w is not None  # resolved by DetectorConfig
        return (
            self.sigma_hat is None and self.k >= T_w and len(self._r) >= cfg.calibration_length - 1
        )

    # ------------------------------------------------------------------ persistence
    def to_state(self) -> dict[str, Any]:
        """JSON-able learned state (with the config), for snapshots."""
        state: dict[str, Any] = {
            "config": self.config.model_dump(mode="json"),
            "k": self.k,
            "buffer": _arr(self.context_view()),
            "raw_buffer": _arr(self.raw_context_view()),
            "calibration_residuals": _arr(np.asarray(self._r).reshape(-1, self.m)),
            "calibration_measurements": _arr(np.asarray(self._y).reshape(-1, self.m)),
            "sigma_hat": _arr(self.sigma_hat),
            "tau_s": self.tau_s,
            "consecutive_alarms": self.consecutive_alarms,
            "consistent": self._consistent,
            "held": self._held,
            "level": _arr(self._level),
            "resyncs": self.resyncs,
            "level_shifts": self.level_shifts,
            "low_recalibrations": self.low_recalibrations,
            "calibration_spikes": self.calibration_spikes,
            "calibration_guard": {
                "spikes": list(self._cal_spikes),
                "void": list(self._cal_void),
                "run": self._cal_run,
            },  # fmt: skip
            "last_alarm_k": self.last_alarm_k,
            "alarms_by_test": dict(self.alarms_by_test),
        }
        if self._far is not None:
            state["horizon"] = {
                "far": self._far.state(_arr),
                "residuals": _arr(np.asarray(self._r_h).reshape(-1, self.m)),
                "at": list(self._r_h_at),
            }
        on = self._on
        if on is not None:
            state["online"] = _online_state(on)
        if self._parity_carry is not None:
            active, parity = self._parity_carry
            state["parity_carry"] = {"active": active.tolist(), "parity": parity.state(_arr)}
        return state

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> StreamDetector:
        det = cls(DetectorConfig(**state["config"]))
        det.k = int(state["k"])
        buf = _load(state["buffer"]).reshape(det.m, -1)
        raw = _load(state.get("raw_buffer", state["buffer"])).reshape(det.m, -1)
        n = buf.shape[1]
        if n > det.config.L or raw.shape[1] != n:
            raise DetectorError(f"state buffer holds {n} values, more than L={det.config.L}")
        for j in range(n):
            det._push(buf[:, j], raw[:, j])
        det._r = list(_load(state.get("calibration_residuals", [])).reshape(-1, det.m))
        det._y = list(_load(state.get("calibration_measurements", [])).reshape(-1, det.m))
        det.consecutive_alarms = int(state.get("consecutive_alarms", 0))
        det._consistent = int(state.get("consistent", 0))
        det._held = int(state.get("held", 0))
        level = _load(state.get("level", np.zeros(det.m)))
        if level.shape == (det.m,):
            det._level = level
        det.resyncs = int(state.get("resyncs", 0))
        det.level_shifts = int(state.get("level_shifts", 0))
        det.low_recalibrations = int(state.get("low_recalibrations", 0))
        det.calibration_spikes = int(state.get("calibration_spikes", 0))
        guard = state.get("calibration_guard") or {}
        det._cal_spikes = [int(at) for at in guard.get("spikes", [])]
        det._cal_void = [int(at) for at in guard.get("void", [])]
        det._cal_run = int(guard.get("run", 0))
        if det._cal_run > 1:  # a run's raw residuals are not in snapshots: void, if a step
            det._cal_raw = [(at, None) for at in det._cal_spikes[1 - det._cal_run :]]
        det.last_alarm_k = int(state.get("last_alarm_k", det.k))
        det.alarms_by_test = {str(k): int(v) for k, v in state.get("alarms_by_test", {}).items()}
        if det._far is not None and state.get("horizon") is not None:
            h = state["horizon"]
            det._far.load(h["far"], _load)
            det._r_h = list(_load(h["residuals"]).reshape(-1, det.m))
            det._r_h_at = [int(a) for a in h["at"]]
        if state.get("sigma_hat") is not None:
            det.sigma_hat = _load(state["sigma_hat"])
            det.tau_s = float(state["tau_s"])
            if det.sigma_hat.size:
                det.sigma_hat_inv = np.linalg.inv(det.sigma_hat)
            else:  # every channel set aside: JSON's [] comes back 1-D
                det.sigma_hat = np.zeros((0, 0))
                det.sigma_hat_inv = np.zeros((0, 0))
            if state.get("online") is not None:
                det._on = _online_from_state(state["online"], det.config)
        carry = state.get("parity_carry")
        if carry is not None and "parity" in det.config.test_names:
            active = np.asarray(carry["active"], dtype=bool)
            det._parity_carry = (active, _parity(det.config, int(active.sum()), carry["parity"]))
        return det


def cross_fitted_scores(Ra: np.ndarray, fit: np.ndarray | None = None) -> np.ndarray:
    """``r' S^-1 r`` of each calibration residual (rows of ``Ra``), each of :data:`FOLDS`
    folds in time order under the Ledoit-Wolf covariance of the other folds: scored as an
    online residual is, by a covariance that never saw it (in-sample scores are smaller,
    and a threshold from them too low). ``fit`` (default every row) marks the rows the
    covariances are fitted on; every row is scored (the calibration guard's spikes,
    module doc, 10.)."""
    n = Ra.shape[0]
    fit = np.ones(n, dtype=bool) if fit is None else fit
    scores = np.empty(n)
    edges = np.linspace(0, n, FOLDS + 1).astype(int)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        S_r, _ = ledoit_wolf(np.concatenate([Ra[:a][fit[:a]], Ra[b:][fit[b:]]]))
        X = Ra[a:b]
        scores[a:b] = np.einsum("ij,ij->i", X @ np.linalg.inv(S_r), X)
    return scores


class GuardBounds:
    """The calibration guard's judge (module doc, 10.), from residuals of the window: per
    channel their median ``centre`` and ``1 / sd`` (0 on a channel that holds its value),
    the spike bound ``k2`` on the statistic ``sum((r - centre)^2 / sd^2)`` and the largest
    ordinary statistic ``peak`` (updated by the caller as the window grows)."""

    __slots__ = ("centre", "inv_sd", "k2", "peak")

    #: a channel beyond this many sd gets the forecast in a spike (the 1e-6 radius of one)
    z1 = float(np.sqrt(stats.chi2.isf(CAL_GUARD_P, 1)))

    def __init__(self, centre: np.ndarray, inv_sd: np.ndarray, k2: float, peak: float):
        self.centre, self.inv_sd, self.k2, self.peak = centre, inv_sd, k2, peak

    def judge(self, r: np.ndarray) -> tuple[float, np.ndarray | None]:
        """The statistic of residual ``r`` and, where it is a spike (beyond ``k2`` and
        :data:`CAL_GUARD_PEAK` squared times ``peak``), the channels that get the
        forecast: those beyond ``z1`` sd, every channel that moves where none is."""
        z = (r - self.centre) * self.inv_sd
        stat = float(z @ z)
        if stat <= self.k2 or stat <= CAL_GUARD_PEAK**2 * self.peak:
            return stat, None
        far = np.abs(z) > self.z1
        return stat, far if far.any() else self.inv_sd > 0


def _positions(at: list[int], n: int) -> np.ndarray:
    """A mask of ``n`` samples, True at the positions ``at`` below ``n``."""
    mask = np.zeros(n, dtype=bool)
    mask[[i for i in at if i < n]] = True
    return mask


def guard_bounds(R: np.ndarray) -> GuardBounds:
    """:class:`GuardBounds` of calibration residuals ``R`` [n, m] (module doc, 10.): the sd
    of a channel estimated as the 95th percentile of ``|r - median|`` over
    :data:`Q95_GAUSS`, and the bound at :data:`CAL_GUARD_RADIUS` times the radius a
    Gaussian vector of the channels that move passes with probability :data:`CAL_GUARD_P`
    (one channel alone: 9.8 sd for one channel, 18.8 for 34). Not the MAD: a feed whose
    residuals are mostly near 0 with regular large ones (a historian's interpolation, a
    sample-and-hold: one sample in five) has a MAD far below its spread, and with it every
    fifth sample was a spike (the interpolated feed of ``experiments/feed_pathologies.py``
    at seed 1: 0.65 -> 0.07x alpha_s).

    >>> g = guard_bounds(np.random.default_rng(0).normal(size=(500, 2)))
    >>> bool(9.0**2 < g.k2 < 12.5**2)  # 10.5 sd for 2 channels
    True
    >>> bool(8 < g.peak < 25)  # the largest statistic of 500 Gaussian pairs
    True
    """
    centre = np.median(R, axis=0)
    q = np.quantile(np.abs(R - centre), 0.95, axis=0)
    inv_sd = np.divide(Q95_GAUSS, q, out=np.zeros_like(q), where=q > 0)
    m = max(1, int(np.count_nonzero(q)))
    k2 = CAL_GUARD_RADIUS**2 * float(stats.chi2.isf(CAL_GUARD_P, m))
    Z = (R - centre) * inv_sd
    return GuardBounds(centre, inv_sd, k2, float(np.max(np.einsum("ij,ij->i", Z, Z))))


def revision_bound(D: np.ndarray) -> np.ndarray:
    """Per channel, the bound of the horizon test's forecast revision (:mod:`.horizon`):
    :data:`HORIZON_REVISION_CLIP` robust sd (1.4826 MAD) of calibration's revisions ``D``
    (rows: samples), ``inf`` where they have no spread. Why: a multi-step forecast from a
    context that holds a jump the one-step tests let pass (a wrapping energy counter's
    wrap, whose size calibration saw) extrapolates the jump: revisions of 24,000 on a
    counter of range 1,000, 16 samples after each wrap, the horizon test at its cap and the
    stream at 2.7x alpha_s (``experiments/feed_pathologies.py``, seed 6). A smooth
    corruption moves a revision by a few sd; a robust sd is that of the plant's own
    revisions, not of the jumps.

    >>> D = np.random.default_rng(0).normal(size=(500, 2)); D[::50, 0] = 1e4
    >>> np.round(revision_bound(D), 0)
    array([20., 18.])
    """
    if D.shape[0] == 0:  # no revisions (a window too short for the test): no bound
        return np.full(D.shape[1], np.inf)
    mad = np.median(np.abs(D - np.median(D, axis=0)), axis=0)
    out = HORIZON_REVISION_CLIP * 1.4826 * mad
    return np.where(out > 0.0, out, np.inf)


def held_channels(Y: np.ndarray) -> np.ndarray:
    """The channels of ``Y`` [n, m] that repeat their previous value exactly on more than
    :data:`HELD_FRACTION` of its samples (sample-and-hold, report by exception, counts)."""
    if len(Y) < 2:
        return np.zeros(Y.shape[1], dtype=bool)
    return np.mean(Y[1:] == Y[:-1], axis=0) > HELD_FRACTION


def longest_run(flags: np.ndarray) -> int:
    """The longest run of consecutive True values of a 1-D boolean array.

    >>> longest_run(np.array([1, 1, 0, 1, 1, 1, 0], dtype=bool)), longest_run(np.zeros(3, bool))
    (3, 0)
    """
    a = np.asarray(flags, dtype=bool)
    if not a.any():
        return 0
    # run lengths from the positions where the padded array changes value
    d = np.diff(np.r_[0, a.astype(np.int8), 0])
    return int((np.flatnonzero(d == -1) - np.flatnonzero(d == 1)).max())


def _cusum(n: int, cfg: DetectorConfig, tests: AbstractSet[str], v: float) -> Cusum:
    return Cusum(
        n,
        cfg.cusum_kappa,
        cfg.alpha("cusum") if "cusum" in tests else None,
        cfg.alpha("lower") if "lower" in tests else None,
        kappa_low=LOWER_KAPPA,
        v=v,
        ceiling=cfg.cusum_ceiling,
    )


def _arr(a: np.ndarray | None) -> dict[str, Any] | None:
    """An array in a snapshot: its bytes in base64 with dtype and shape (``_load`` reads it
    back, and the nested lists of older snapshots too). Lists of floats cost ~7 ms and
    ~530 kB per IEEE-14 stream (the replay ring alone 17,000 floats); the bytes 0.1 ms and a
    third of the size, and round-trip bit for bit."""
    if a is None:
        return None
    a = np.ascontiguousarray(a)
    kind = "i8" if a.dtype.kind in "iub" else "f8"
    data = a.astype("<" + kind, copy=False).tobytes()
    return {kind: base64.b64encode(data).decode("ascii"), "shape": list(a.shape)}


def _load(x: Any, dtype: type = np.float64) -> np.ndarray:
    """What :func:`_arr` wrote (or a nested list) as an array of ``dtype``."""
    if isinstance(x, dict):
        kind = "i8" if "i8" in x else "f8"
        a = np.frombuffer(base64.b64decode(x[kind]), dtype="<" + kind).reshape(x["shape"])
        return a.astype(dtype)  # a writable copy
    return np.asarray(x, dtype=dtype)


def _handed_over(cfg: DetectorConfig) -> float:
    """``R`` of the budget handover (module doc, 8.): the shares of ``alpha_s`` of the
    configured tests of :data:`HANDED_OVER`."""
    return sum(cfg.alpha(t) for t in HANDED_OVER if t in cfg.test_names)


def _online_state(on: _Online) -> dict[str, Any]:
    s: dict[str, Any] = {
        "active": on.active.tolist(),
        "degenerate_tol": _arr(on.degenerate_tol),
        "scores": _arr(on.scores.sorted) if on.scores is not None else None,
        "off": on.off,
        "sigma_cal": _arr(on.sigma_cal),
        "mismatch": on.mismatch,
        "steps": on.steps,
        "repeats": on.repeats,
        "repeat_run": on.repeat_run,
        "hold_episodes": on.hold_episodes,
        "hold_longest": on.hold_longest,
        "learned_repeats": on.learned_repeats,
        "last_hold_k": on.last_hold_k,
        "theta": _arr(on.theta),
        "held": on.held.tolist(),
        "handover_u": on.handover_u,
    }
    if on.cusum is not None:
        s["cusum"] = [on.cusum.up, on.cusum.low]
        s["cusum_v"] = on.cusum.v
    if on.tracker is not None:
        s["tracker"] = {"sigma": _arr(on.tracker.sigma), "inv": _arr(on.tracker.inv),
                        "updates": on.tracker.updates}  # fmt: skip
    if on.subspace is not None:
        sub = on.subspace
        s["subspace"] = {"mu": _arr(sub.mu), "d": _arr(sub.d), "P": _arr(sub.P),
                         "var": sub.var, "tau": on.subspace_tau}  # fmt: skip
        if on.subspace_mean is not None:
            wm = on.subspace_mean
            s["subspace"]["window"] = {"ring": _arr(wm._ring), "head": wm._head, "n": wm._n}
        if on.subspace_scores is not None and on.subspace_cusum is not None:
            s["subspace"]["scores"] = _arr(on.subspace_scores.sorted)
            s["subspace"]["cusum"] = on.subspace_cusum.up
    if on.scale is not None:
        s["scale"] = on.scale.state()
    for attr, _ in _CORRECTIONS:
        correction = getattr(on, attr)
        if correction is not None:
            s[attr] = correction.state()
    if on.parity is not None:
        s["parity"] = on.parity.state(_arr)
    if on.horizon is not None:
        s["horizon"] = on.horizon.state(_arr)
    if on.replay is not None:
        rp = on.replay
        s["replay"] = {"d": _arr(rp.d), "eps": rp.eps, "hist": _arr(rp._hist[: rp.H]), "n": rp._n,
                       "head": rp._head, "run": _arr(rp._run)}  # fmt: skip
    return s


def _online_from_state(s: dict[str, Any], cfg: DetectorConfig) -> _Online:
    on = _Online()
    on.active = np.asarray(s["active"], dtype=bool)
    on.all_active = bool(on.active.all())
    on.degenerate_tol = _load(s["degenerate_tol"])
    on.off = dict(s.get("off", {}))
    on.mismatch = float(s.get("mismatch", 1.0))
    on.steps = int(s.get("steps", 0))
    on.repeats = int(s.get("repeats", 0))
    on.repeat_run = int(s.get("repeat_run", 0))
    on.hold_episodes = int(s.get("hold_episodes", 0))
    on.hold_longest = int(s.get("hold_longest", 0))
    on.learned_repeats = int(s.get("learned_repeats", 0))
    on.last_hold_k = int(s.get("last_hold_k", 0))
    # a snapshot from before the per-channel blend: theta on every channel, as it ran then
    theta = s.get("theta")
    on.theta = _load(theta) if theta is not None else np.full(on.active.size, cfg.theta)
    on.held = np.asarray(s.get("held", []), dtype=bool)
    if "handover_u" in s:
        on.handover_u = float(s["handover_u"])
    else:  # a snapshot from before the handover: its other tests' alarms were not counted,
        # so they are taken to have used their shares (step starts at its own, module doc 8.)
        on.handover_u = _handed_over(cfg) * on.steps
    if s.get("sigma_cal") is not None:
        on.sigma_cal = _load(s["sigma_cal"])
    if s.get("scores") is not None:
        on.scores = NormalScores(_load(s["scores"]))
    tests = set(cfg.tests or ())
    if "cusum" in s and on.scores is not None:
        n = on.scores.n
        on.cusum = _cusum(n, cfg, tests, float(s.get("cusum_v", 1.0)))
        on.cusum.up, on.cusum.low = (float(v) for v in s["cusum"])
    if "tracker" in s:
        # built from the calibration's sigma_hat (the floor's units), then given its state
        tracked = _load(s["tracker"]["sigma"])
        on.tracker = CovarianceTracker(
            tracked if on.sigma_cal is None else on.sigma_cal, cfg.tracking_halflife
        )
        on.tracker.sigma = tracked
        on.tracker.updates = int(s["tracker"]["updates"])
        on.tracker.inv = _load(s["tracker"]["inv"])
    if "subspace" in s:
        sub = s["subspace"]
        on.subspace = Subspace(
            _load(sub["mu"]), _load(sub["d"]), _load(sub["P"]), float(sub["var"])
        )
        on.subspace_tau = float(sub["tau"])
        if "window" in sub:
            w = sub["window"]
            wm = WindowMean(on.subspace.q, SUBSPACE_WINDOW, on.subspace.var,
                            cfg.alpha("subspace_mean"))  # fmt: skip
            wm._ring = _load(w["ring"])
            wm._head, wm._n = int(w["head"]), int(w["n"])
            wm._sum = wm._ring.sum(axis=0)
            on.subspace_mean = wm
        if "scores" in sub:
            on.subspace_scores = NormalScores(_load(sub["scores"]))
            on.subspace_cusum = Cusum(
                on.subspace_scores.n, cfg.cusum_kappa, cfg.alpha("subspace_cusum"), None
            )
            on.subspace_cusum.up = float(sub["cusum"])
    if "scale" in s and cfg.scale_halflife:
        on.scale = LocalScale.from_state(s["scale"], cfg.scale_halflife)
    _attach_corrections(on, cfg, tests, s)  # a snapshot from before one: its c starts at 1
    if "parity" in s and "parity" in tests:
        on.parity = _parity(cfg, int(on.active.sum()), s["parity"])
    if "horizon" in s and "horizon" in tests:
        h = s["horizon"]
        scale = None
        if "scale" in h and cfg.horizon_halflife:
            scale = LocalScale.from_state(h["scale"], cfg.horizon_halflife)
        channels = None if h.get("channels") is None else _load(h["channels"], np.int64)
        ma = int(on.active.sum()) if channels is None else channels.size
        adaptive = _adaptive(cfg, "horizon", h.get("adaptive"), ma) if cfg.adapt_rate else None
        clip = _load(h["clip"])
        if clip.size == cfg.m:  # a snapshot from before the revision's bound: none
            clip = np.concatenate([clip, np.full(cfg.m, np.inf)])
        on.horizon = HorizonTest(_load(h["inv"]), float(h["tau"]), cfg.horizon, clip, scale,
                                 adaptive, channels)  # fmt: skip
        on.horizon.quiet = int(h.get("quiet", 0))
    if "replay" in s:
        rp = s["replay"]
        on.replay = ReplayFingerprint(
            _load(rp["d"]), cfg.replay_history, cfg.replay_window, float(rp["eps"])
        )
        hist = _load(rp["hist"])
        if hist.shape[0] == cfg.replay_history:  # a snapshot of the single ring
            hist = np.concatenate([hist, hist])
        on.replay._hist = hist
        on.replay._n, on.replay._head = int(rp["n"]), int(rp["head"])
        on.replay._run = _load(rp["run"], np.int64)
    return on


#: the tests behind :func:`fmguard.engine.online_tests.online_step`'s flags, in the order
#: the Python path lists them
_FLAG_TESTS = (
    (STEP, "step"), (CUSUM, "cusum"), (LOWER, "lower"), (HORIZON, "horizon"), (REPLAY, "replay"),
)  # fmt: skip
_TESTS_MASK = STEP | CUSUM | LOWER | REPLAY | HORIZON
#: the tests that fired, for each value of ``flags & _TESTS_MASK``
_FIRED = tuple(tuple(name for bit, name in _FLAG_TESTS if f & bit) for f in range(_TESTS_MASK + 1))
#: empty stand-ins for the arrays of a part that is off (no replay fingerprint, no tracker)
_NO_MATRIX = np.zeros((0, 0))
_NO_VECTOR = np.zeros(0)
_NO_INDEX = np.zeros(0, dtype=np.int64)


def _compiled_tests_apply(on: _Online, cfg: DetectorConfig) -> bool:
    """Whether :func:`fmguard.engine.online_tests.online_tests` computes exactly what the
    Python tests would (its module docstring): every channel active, the step, CUSUM and
    lower tests with their three corrections, the local scale, no exact repeats in
    calibration nor an allowance for them, the horizon test only with its local scale and
    correction, and no subspace or parity test (they stay in Python)."""
    return (
        on.all_active
        and not on.repeats
        and not cfg.repeat_allowance
        and not on.learned_repeats
        and "step" in cfg.test_names
        and on.cusum is not None
        and on.scores is not None
        and on.scale is not None
        and on.adaptive is not None
        and on.adaptive_cusum is not None
        and on.adaptive_lower is not None
        and on.subspace is None
        and on.parity is None
        and (
            on.horizon is None or (on.horizon.scale is not None and on.horizon.adaptive is not None)
        )
    )


def _parity(cfg: DetectorConfig, m: int, state: dict[str, Any] | None = None) -> Parity:
    """The parity test (:mod:`.parity`) on ``m`` active channels, from the configuration;
    restored from a snapshot's ``state`` where there is one."""
    parity = Parity(m, cfg.alpha("parity"), cfg.cusum_kappa, learn=cfg.parity_learn,
                    window=cfg.parity_window, ratio=cfg.parity_ratio,
                    halflife=cfg.parity_halflife, adapt_rate=cast(float, cfg.adapt_rate),
                    adapt_max=cfg.adapt_max, adapt_run=cfg.adapt_run,
                    max_run=cfg.parity_max_run, settle=cfg.parity_settle)  # fmt: skip
    if state is not None:
        parity.load(state, _load)
    return parity


#: the online threshold corrections (:mod:`.adaptive`): ``_Online`` attribute (also the
#: snapshot key) and the test whose threshold it corrects
_CORRECTIONS = (("adaptive", "step"), ("adaptive_cusum", "cusum"), ("adaptive_lower", "lower"))


def _corrections(on: _Online) -> list[tuple[str, AdaptiveThreshold | None]]:
    """Each test's online threshold correction (None where it has none): ``step``,
    ``cusum``, ``lower`` and, where the horizon test is on, ``horizon``."""
    out = [(test, getattr(on, attr)) for attr, test in _CORRECTIONS]
    if on.horizon is not None:
        out.append(("horizon", on.horizon.adaptive))
    return out


def _overrule(on: _Online, test: str) -> None:
    """A resync overruled ``test``'s alarm on this step: its correction counts the step as
    no exceedance (:meth:`fmguard.engine.adaptive.AdaptiveThreshold.overrule`)."""
    a = dict(_corrections(on)).get(test)
    if a is not None:
        a.overrule()


def _attach_corrections(
    on: _Online, cfg: DetectorConfig, tests: AbstractSet[str], state: dict[str, Any],
    step_guard: float | None = None,
) -> None:  # fmt: skip
    """Give ``on`` the online correction of each configured ``step``, ``cusum`` and ``lower``
    threshold, from a snapshot's ``state`` where it has one (the CUSUM's need the CUSUM);
    ``step_guard``: the step floor's guard from calibration's scores."""
    if not cfg.adapt_rate:
        return
    m = int(on.active.sum())
    for attr, test in _CORRECTIONS:
        if test in tests and (test == "step" or on.cusum is not None):
            guard = step_guard if test == "step" else None
            setattr(on, attr, _adaptive(cfg, test, state.get(attr), m, guard))


def _adaptive(cfg: DetectorConfig, test: str, state: dict[str, Any] | None, m: int,
              guard: float | None = None) -> AdaptiveThreshold:  # fmt: skip
    """The online correction of ``test``'s threshold (:mod:`.adaptive`), from a snapshot's
    ``state`` when there is one; ``m`` the channels of its statistic and ``guard`` the floor's
    guard from its calibration scores (:func:`fmguard.engine.adaptive.guard_for`; a
    snapshot's own where it has one, the chi-square form for one from before it)."""
    a = state or {}
    # a snapshot from before the warm start: its stream is past it (n as good as infinite)
    n = float(a.get("n", 1e18 if a else 0.0))
    if a:
        guard = None if a.get("guard") is None else float(a["guard"])
    floored = test in FLOORED
    c = AdaptiveThreshold(cfg.alpha(test), cast(float, cfg.adapt_rate), cfg.adapt_max,
                          cfg.adapt_run, float(a.get("x", 0.0)), int(a.get("streak", 0)),
                          cfg.adapt_boost, float(cfg.adapt_warmup or 0), n,
                          float(a.get("k", 0.0)), float(a.get("t0", 0.0)),
                          floor_for(cfg.adapt_min, cfg.alpha(test), m, guard)
                          if floored else 1.0)  # fmt: skip
    if floored:
        c.guard = guard
    return c
