// trajbench results page: sorting on top of complete static tables, and opening a
// model's details (or a table holding a cited cell) from a link. Nothing is fetched.
(function () {
  "use strict";

  function value(row, key) {
    var cell = row.querySelector('td[data-column="' + key.column + '"][data-metric="' + key.metric + '"]');
    var v = cell ? cell.getAttribute("data-value") : "";
    return v === "" || v === null ? null : parseFloat(v);
  }

  // rows without a number go last in either direction; ties keep the table order
  function sortTable(table, column, metric, descending) {
    var body = table.tBodies[0];
    var rows = Array.prototype.slice.call(body.rows);
    var key = { column: column, metric: metric };
    rows.sort(function (a, b) {
      var x = value(a, key), y = value(b, key);
      if (x === null || y === null) {
        if (x === y) return order(a) - order(b);
        return x === null ? 1 : -1;
      }
      if (x !== y) return descending ? y - x : x - y;
      return order(a) - order(b);
    });
    rows.forEach(function (r) { body.appendChild(r); });
    table.querySelectorAll("th[data-sort]").forEach(function (th) {
      if (th.getAttribute("data-sort") === column + "-" + metric) {
        th.setAttribute("aria-sort", descending ? "descending" : "ascending");
      } else {
        th.removeAttribute("aria-sort");
      }
    });
  }

  function order(row) { return parseInt(row.getAttribute("data-order"), 10); }

  function tableOrder(table) {
    var body = table.tBodies[0];
    Array.prototype.slice.call(body.rows)
      .sort(function (a, b) { return order(a) - order(b); })
      .forEach(function (r) { body.appendChild(r); });
    table.querySelectorAll("th[aria-sort]").forEach(function (th) { th.removeAttribute("aria-sort"); });
  }

  document.querySelectorAll("table.sortable").forEach(function (table) {
    table.querySelectorAll("th[data-sort]").forEach(function (th) {
      var button = document.createElement("button");
      button.type = "button";
      button.textContent = th.textContent;
      button.title = "Sort by " + th.getAttribute("aria-label");
      th.textContent = "";
      th.appendChild(button);
      button.addEventListener("click", function () {
        var parts = th.getAttribute("data-sort").split("-");
        var descending = th.getAttribute("aria-sort") === "ascending";
        sortTable(table, parts[0], parts[1], descending);
      });
    });
  });

  var form = document.getElementById("sort-controls");
  var boards = document.querySelectorAll(".board");
  function showMode(mode) {
    boards.forEach(function (b) { b.hidden = b.getAttribute("data-mode") !== mode; });
  }
  if (form && boards.length) {
    form.hidden = false;
    showMode(form.elements.mode.value);
    var apply = function () {
      var mode = form.elements.mode.value;
      showMode(mode);
      var board = document.querySelector('.board[data-mode="' + mode + '"] table');
      sortTable(board, form.elements.column.value, form.elements.metric.value, false);
    };
    form.elements.column.addEventListener("change", apply);
    form.elements.metric.addEventListener("change", apply);
    form.elements.mode.addEventListener("change", apply);
    form.elements.reset.addEventListener("click", function () {
      document.querySelectorAll("table.sortable").forEach(tableOrder);
    });
  }

  // a link to a model's details, a cell inside a closed table, or a hidden board
  function reveal(id) {
    var target = id && document.getElementById(id);
    if (!target) return;
    for (var el = target; el; el = el.parentElement) {
      if (el.tagName === "DETAILS") el.open = true;
      if (el.classList && el.classList.contains("board") && el.hidden && form) {
        form.elements.mode.value = el.getAttribute("data-mode");
        showMode(form.elements.mode.value);
      }
    }
    target.scrollIntoView();
  }
  window.addEventListener("hashchange", function () { reveal(location.hash.slice(1)); });
  if (location.hash) reveal(location.hash.slice(1));
})();
