// The questions open once the video has played to its end.
const video = document.getElementById('video');
video.addEventListener('ended', () => {
  document.getElementById('questions').disabled = false;
  document.getElementById('hint').textContent = 'Please answer the questions below. You may watch the video again.';
  document.querySelector('#questions input').focus();
});
