//! What steers a trial's runs: the policy's forward on the loop's thread, in
//! lockstep (DINO-CVA, the LSTM, the ground truth, a trained perception).

use super::*;

/// A policy stepped one tick at a time, in the trial's own thread (the
/// session's `control::pilot::Pilot` runs on a worker and is polled).
pub(super) trait StepPolicy {
    /// Adds frame k and tick k's state (its command, the positions it began at).
    fn push(&mut self, frame: &Frame, state: TickState) -> Result<()>;
    /// The plan for the ticks after the newest frame (one command, or a horizon head's K).
    fn plan(&mut self) -> Result<Vec<JoystickState>>;
    /// The ground-truth tokens' shape (tokens, dim) for a pilot that reads
    /// the simulator's truth in place of frames (`EncoderSource::Truth`).
    fn truth_shape(&self) -> Option<(i64, i64)> {
        None
    }
    /// Adds frame k as its ground-truth tokens [P, d], and tick k's state.
    fn push_truth(&mut self, _tokens: &Tensor, _state: TickState) -> Result<()> {
        Err(LearnError::Input("this pilot reads camera frames, not ground truth".into()))
    }
}

/// The ceiling: the head reading the simulator's truth of each frame.
pub(super) struct TruthStepper {
    pub(super) core: EngineCore,
    pub(super) shape: (i64, i64),
}

impl StepPolicy for TruthStepper {
    fn push(&mut self, _frame: &Frame, _state: TickState) -> Result<()> {
        Err(LearnError::Input(crate::policy::encoder::TRUTH_ONLY.into()))
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        Ok(self.core.plan()?)
    }
    fn truth_shape(&self) -> Option<(i64, i64)> {
        Some(self.shape)
    }
    fn push_truth(&mut self, tokens: &Tensor, state: TickState) -> Result<()> {
        Ok(self.core.push_tokens(tokens, state)?)
    }
}

/// A head on truth-shaped tokens fed a trained perception's tokens of each
/// camera frame and the goal image (`learn::perception`): what the ceiling
/// becomes when the truth must be seen.
pub(super) struct PerceptionStepper {
    pub(super) core: EngineCore,
    pub(super) shape: (i64, i64),
    pub(super) perception: std::rc::Rc<Perception>,
    pub(super) goal: Frame,
}

impl StepPolicy for PerceptionStepper {
    fn push(&mut self, frame: &Frame, state: TickState) -> Result<()> {
        let v = self.perception.tokens(frame, &self.goal, self.shape.0, self.shape.1)?;
        Ok(self.core.push_tokens(&as_cached(&v, self.shape), state)?)
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        Ok(self.core.plan()?)
    }
}

pub(super) struct DinoStepper(pub(super) EngineCore);

impl StepPolicy for DinoStepper {
    fn push(&mut self, frame: &Frame, state: TickState) -> Result<()> {
        Ok(self.0.push_frames(&[(frame, state)])?)
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        Ok(self.0.plan()?)
    }
}

/// The LSTM over the last N commands (a short start padded with the first, as the engine does).
pub(super) struct LstmStepper<'a> {
    pub(super) lstm: &'a Lstm,
    pub(super) stats: StateStats,
    pub(super) states: Vec<[f32; 3]>,
}

impl StepPolicy for LstmStepper<'_> {
    fn push(&mut self, _frame: &Frame, state: TickState) -> Result<()> {
        self.states.push(self.stats.normalise(state.command));
        Ok(())
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        let _g = tch::no_grad_guard();
        let n = self.lstm.config.seq_len as usize;
        let len = self.states.len();
        let w: Vec<f32> = (0..n).flat_map(|i| self.states[(len + i).saturating_sub(n).min(len - 1)]).collect();
        let y = self.lstm.forward(&Tensor::from_slice(&w).reshape([1, n as i64, 3]));
        let v: Vec<f32> = Vec::try_from(y.reshape([-1]).to_kind(Kind::Float))?;
        Ok(vec![JoystickState::new(v[0], v[1], v[2])])
    }
}
