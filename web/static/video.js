// The questions open once the video has played to its end. After a form the
// server refused as too early, they open by themselves when its watch-time
// rule allows (the page says in how many ms), whatever the video does.
const video = document.getElementById('video');
const questions = document.getElementById('questions');
const hint = document.getElementById('hint');
const open = () => {
  questions.disabled = false;
  hint.textContent = 'Please answer the questions below. You may watch the video again.';
  document.querySelector('#questions input').focus();
};
const wait = questions.dataset.opensInMs;
if (wait !== undefined) {
  const opensAt = Date.now() + Number(wait);
  const tick = () => {
    const left = opensAt - Date.now();
    if (left <= 0) {
      open();
    } else {
      hint.textContent = 'The questions open again in ' + Math.ceil(left / 1000) + ' s.';
      setTimeout(tick, Math.min(left, 1000));
    }
  };
  tick();
} else {
  video.addEventListener('ended', open);
}
