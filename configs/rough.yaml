# rsl_rl on rough ground (3 cm peak to peak), otherwise the default run.
name: hantr-rough
env:
  terrain: rough
  rough_amplitude: 0.03
