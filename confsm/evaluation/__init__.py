"""Judging what was learned: held-out sets and evaluators, statistics, `confsm compare` and its runners,
and the report. It reads run folders (`confsm.run`) and starts runs through `confsm.compose`."""
